"""Hill-type force curves (MuscleVAE supplementary eq. 25): the only home of the curves and constants.

    f_m = f0 s (a f_l(l̄) f_v(l̄') + f_PE(l̄))

`deficit.muscles.kernels` compiles the same curves (numba reads these constants at compile time);
tests check the compiled and the numpy versions agree.
"""
from __future__ import annotations

import numpy as np

KPE = 4.0  # passive force-length shape (Thelen 2003 / MASS)
E0 = 0.6  # passive strain at f0
FV_VMAX = 10.0  # max shortening velocity, l̄ per second (eq. 25)
PE_NORM = 1.0 / (np.exp(KPE) - 1.0)  # passive curve normalizer: f_PE(1 + e0) = 1


def force_length_active(lbar: np.ndarray) -> np.ndarray:
    """Normalized active force-length curve f_l(l̄) = exp(-(l̄-1)²/0.5) (eq. 25)."""
    d = np.asarray(lbar, dtype=float) - 1.0
    return np.exp(d * d * -2.0)  # the kernel's operation order: same bits on the hot path


def force_velocity(lbar_dot: np.ndarray) -> np.ndarray:
    """Normalized force-velocity curve f_v(l̄') (eq. 25); l̄' in 1/s, >0 lengthening."""
    v = np.clip(np.asarray(lbar_dot, dtype=float), -FV_VMAX, None)
    vs = np.minimum(v, 0.0)
    out = (-FV_VMAX - vs) / (-FV_VMAX + 5.0 * vs)
    pos = v > 0.0
    if pos.any():
        vp = v[pos]
        out[pos] = 1.5 + 0.5 * (-FV_VMAX + vp) / (37.8 * vp + FV_VMAX)
    return out


def force_length_passive(lbar: np.ndarray) -> np.ndarray:
    """Normalized passive force (exp(kPE (l̄-1)/e0) - 1) / (exp(kPE) - 1) for l̄ > 1, else 0."""
    x = np.maximum(np.asarray(lbar, dtype=float) - 1.0, 0.0)
    return (np.exp(x * (KPE / E0)) - 1.0) * PE_NORM  # the kernel's operation order
