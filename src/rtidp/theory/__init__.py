"""Why warm-started denoising converges, and choosing RTI's start step K' from that automatically.

contraction: the per-step Lipschitz factor c_k of the DDPM reverse step and its product C(K');
lipschitz: power-iteration estimates of L_k and of the local step-map factor m_k for a policy;
tune: the offline K' table, the choice of K', and the JSON file that carries the chosen steps.
"""

from rtidp.theory.contraction import cumulative_factors, step_factors
from rtidp.theory.lipschitz import LipschitzEstimate, estimate_lipschitz, jacobian_norms
from rtidp.theory.tune import (
    CRITERIA,
    KRow,
    StepsFileError,
    TuneResult,
    choose_k,
    consecutive_pairs,
    criterion_scores,
    deviation_scores,
    format_table,
    load_method,
    load_steps,
    save_steps,
    tune_k,
)

__all__ = [
    "CRITERIA",
    "KRow",
    "LipschitzEstimate",
    "StepsFileError",
    "TuneResult",
    "choose_k",
    "consecutive_pairs",
    "criterion_scores",
    "cumulative_factors",
    "deviation_scores",
    "estimate_lipschitz",
    "format_table",
    "jacobian_norms",
    "load_method",
    "load_steps",
    "save_steps",
    "step_factors",
    "tune_k",
]
