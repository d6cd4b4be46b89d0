"""How far apart two float32 computations of the same function may be when they need not be bit-identical.

Used where a result is compared with goldens recorded on another machine or by another library, or with another
kernel implementation (ONNX Runtime, TorchScript's optimize_for_inference, a network of other layer shapes). Such
results differ by rounding only: on another CPU (AVX2 or AVX-512, another vendor) oneDNN, MKL and ATen block
their sums differently, fuse multiply-adds differently and use other exp/log/sin/pow approximations, and
torch's normal sampler has its own code per instruction set. Comparisons that run the same kernels on the same
inputs in the same order stay `torch.equal` in the tests: they are exact on any machine.

The bound, for a float32 output y computed through `depth` layers (or operations) whose rounding may differ:

    |y_a - y_b| <= C * EPS32 * M * sqrt(depth),   M = max |reference| unless a larger magnitude is passed

- each layer (a convolution, matrix product or normalisation) leaves a relative rounding error of order
  EPS32 = 2**-23 at the scale of its output (what survives blocked / FMA summation); the networks here keep
  their activations at the order of the output (GroupNorm), so that scale is M;
- errors of consecutive layers are independent and of random sign, so over `depth` layers they add as a random
  walk: sqrt(depth) (the model of probabilistic rounding-error analysis, Higham and Mary 2019, with a layer
  in place of a single addition);
- C = 4: both results carry such an error (sqrt 2), and the largest of a few hundred compared outputs lies about
  3 standard deviations out (sqrt(2 ln N) ~ 3 for N ~ 100-1000): sqrt(2) * 3 ~ 4.

Checked on an AMD EPYC (AVX2), natively and with other kernel paths (ATEN_CPU_CAPABILITY=default, which also
gives the scalar normal sampler that AVX-512 machines use; ONEDNN_MAX_CPU_ISA=SSE41; MKL_CBWR=COMPATIBLE;
all at once): the largest difference reached 0.67 of this bound (ONNX Runtime against eager on the tiny
network), the network goldens of diffusion_policy, LeRobot and SDP at most 0.34, the 100-step chunks 0.06.

For an iterated sampler, `depth` is the number of network layers times the number of steps: a random walk through
every layer of every step, without crediting the denoiser's contraction of earlier errors (measured: far smaller).
Elementwise formulas use depth = the number of operations whose rounding may differ (IEEE +, -, *, /, sqrt are
exact on every machine; pow, exp, log and the noise draw are not).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

EPS32 = float(torch.finfo(torch.float32).eps)  # 2**-23: the spacing of float32 numbers at 1
C = 4.0
LAYERS = (nn.Conv1d, nn.Conv2d, nn.ConvTranspose1d, nn.Linear, nn.GroupNorm, nn.LayerNorm, nn.BatchNorm1d,
          nn.BatchNorm2d)
"""Layers whose output is a sum over many inputs (a convolution, a matrix product, a normalisation's mean and
variance): where two implementations round differently."""


def layer_depth(module: nn.Module) -> int:
    """The number of reducing layers in `module` (all branches counted: a slight over-count of the longest path)."""
    return sum(isinstance(m, LAYERS) for m in module.modules())


def _tensor(x) -> torch.Tensor:
    return x.detach() if torch.is_tensor(x) else torch.as_tensor(np.asarray(x))


def _max_abs(x) -> float:
    return float(_tensor(x).abs().max())


def float32_atol(reference, depth: int, magnitude: float | None = None) -> float:
    """C * EPS32 * M * sqrt(depth), M = `magnitude` or max |reference| (see the module docstring)."""
    m = _max_abs(reference) if magnitude is None else float(magnitude)
    return C * EPS32 * m * math.sqrt(depth)


def assert_float32_close(actual, reference, depth: int, magnitude: float | None = None, what: str = "",
                         extra: float = 0.0) -> float:
    """Assert max |actual - reference| <= float32_atol(reference, depth, magnitude) + extra; returns the difference.

    extra: a separately derived allowance (e.g. a known formula difference), added to the rounding bound."""
    a, r = _tensor(actual), _tensor(reference)
    assert a.shape == r.shape, f"{what}: shape {tuple(a.shape)} != {tuple(r.shape)}"
    diff = float((a.double() - r.double()).abs().max())
    tol = float32_atol(r, depth, magnitude) + extra
    assert diff <= tol, (f"{what}: max abs diff {diff:.3g} > {tol:.3g} (= {C:g} * eps32 * "
                         f"{_max_abs(r) if magnitude is None else magnitude:.3g} * sqrt({depth}) + {extra:.3g})")
    return diff
