"""The residual gain error in motion, as measurement noise and as the fault screening's allowance.

After the engine undoes each gyro's calibrated relative gain G_i (core/array_gains.py), what is
left in motion is e_i = ΔG_i ω: what the 3×3 gain model does not hold (κ_i, ``gain_residual``: the
fit's rms misfit per rad/s of rate, per sensor axis) and the gain's own uncertainty (σ_G,ab, from
``gain_interval_95``). Per sensor axis a its variance is

    Σ_g,ia |ω|²,    Σ_g,ia = κ_ia² + Σ_b σ_G,ab²,

added to the sample's white-noise variance R_i (see core/model.py): R_i + diag(Σ_g,i)·|ω|², with
|ω|² = |ν̂|² + tr P_νν at the filter's prior. An epoch whose term stays under
:data:`NEGLIGIBLE` of every white variance (|ω| from its own samples) keeps the white R and the
frozen periodic gains; the others take the exact filter.

The fault screening's residual z_i − ẑ_¬i then carries e_i minus the others' mean error, of
variance up to (1 + 1/(n − 1))·max Σ_g per rad/s²: its scale-factor allowance s_f
(core/faults) is the square root of that instead of the fixed ``fault_scale_factor_tolerance``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from virtual_gyro.core.calibration import Calibration

if TYPE_CHECKING:
    from virtual_gyro.core.faults import FaultConfig
    from virtual_gyro.core.fusion_params import FusionParams

#: the two-sided 95 % normal quantile (a 95 % half-width over it is one standard deviation)
Z95 = 1.959964
#: the term's share of the white variance below which it is left out (weights change < 1 %)
NEGLIGIBLE = 0.01


def gain_noise(cal: Calibration) -> np.ndarray | None:
    """Σ_g (N, 3) per sensor-frame axis, per (rad/s)² of |ω|²: κ_ia² + Σ_b σ_G,ab², σ_G the 95 %
    half-width / 1.96; None when no sensor has a ``gain_residual`` (the gains alone, if any,
    are taken as exact)."""
    if all(s.gain_residual is None for s in cal.sensors):
        return None
    out = np.zeros((cal.n, 3))
    for i, s in enumerate(cal.sensors):
        if s.gain_residual is not None:
            out[i] += np.asarray(s.gain_residual, float) ** 2
        if s.gain_interval_95 is not None:
            sd = (s.gain_interval_95[..., 1] - s.gain_interval_95[..., 0]) / (2 * Z95)
            out[i] += (sd ** 2).sum(axis=1)
    return out


def scale_factor_tolerance(sigma_g: np.ndarray) -> float:
    """s_f = √((1 + 1/(n − 1))·max Σ_g): the fault screening's allowance per rad/s of rate."""
    n = sigma_g.shape[0]
    return math.sqrt((1.0 + 1.0 / max(n - 1, 1)) * float(np.max(sigma_g)))


def fault_config(cal: Calibration, params: FusionParams) -> FaultConfig:
    """The fault detector's configuration, its scale-factor allowance from Σ_g when the
    calibration has a residual gain error (else ``fault_scale_factor_tolerance`` as given)."""
    cfg, sg = params.fault_config(), gain_noise(cal)
    return cfg if sg is None else replace(cfg, scale_factor_tolerance=scale_factor_tolerance(sg))


class GainResidual:
    """Σ_g of each sensor (N, 3) against its white per-sample variance ``white`` (N, 3) rad²/s²."""

    def __init__(self, sigma_g: np.ndarray, white: np.ndarray) -> None:
        self.sigma_g = np.asarray(sigma_g, dtype=float)
        #: |ω|² (rad²/s²) from which each sensor's term counts: NEGLIGIBLE × its white variance
        self.onset = NEGLIGIBLE * white.min(axis=1) / np.maximum(self.sigma_g.max(axis=1), 1e-300)

    def moving(self, sensor: np.ndarray, y: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """(E,) the epochs (first rows ``starts``) with a sample y (sensor frame, bias removed:
        |y| = |ω| + noise) past its sensor's onset."""
        past = np.einsum('ka,ka->k', y, y) >= self.onset[sensor]
        return np.logical_or.reduceat(past, starts) if starts.size else np.zeros(0, bool)

    def add(self, R: np.ndarray, sens: tuple[int, ...], omega: np.ndarray, P_omega: np.ndarray
            ) -> np.ndarray:
        """R + diag(Σ_g,i)·(|ν̂|² + tr P_νν) on each sample's block (sensors ``sens``, in order)."""
        w2 = float(omega @ omega + np.trace(P_omega))
        R = R.copy()
        idx = np.arange(3 * len(sens))
        R[idx, idx] += (self.sigma_g[list(sens)] * w2).reshape(-1)
        return R
