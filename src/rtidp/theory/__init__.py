"""Why warm-started denoising converges, and choosing RTI's start step K' from that automatically.

contraction: the per-step Lipschitz factor c_k of the DDPM reverse step and its product C(K');
lipschitz: power-iteration estimates of L_k and of the local step-map factor m_k for a policy;
tune: the offline K' table and the choice of K' (written as a sampler file: rtidp.sampling.specfile).
"""

from rtidp.theory.contraction import cumulative_factors, step_factors
from rtidp.theory.lipschitz import LipschitzEstimate, estimate_lipschitz, jacobian_norms
from rtidp.theory.tune import (
    CRITERIA,
    KRow,
    TuneResult,
    choose_k,
    consecutive_pairs,
    criterion_scores,
    deviation_scores,
    format_table,
    save_steps,
    tune_k,
)

__all__ = [
    "CRITERIA",
    "KRow",
    "LipschitzEstimate",
    "TuneResult",
    "choose_k",
    "consecutive_pairs",
    "criterion_scores",
    "cumulative_factors",
    "deviation_scores",
    "estimate_lipschitz",
    "format_table",
    "jacobian_norms",
    "save_steps",
    "step_factors",
    "tune_k",
]
