"""The fault detector of an engine's calibration, parameters and model (core/faults): its noise,
drift allowance and turn-on bias prior. Pure numpy."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from virtual_gyro.core.calibration import Calibration
from virtual_gyro.core.calibration_defaults import turn_on_bias_stddev
from virtual_gyro.core.faults import FaultDetector
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.gain_residual import fault_config
from virtual_gyro.core.ieee952 import FLICKER
from virtual_gyro.core.model import Model


def make_fault_detector(cal: Calibration, params: FusionParams, model: Model,
                        bias_prior: np.ndarray | None = None, defaulted: Sequence[int] = ()) -> FaultDetector:
    """The fault detector of these parameters, calibration and model: the filter's per-sample white
    noise N_w (N and Q, build_model), the calibrated drift over the baseline T_b,
    K_eff²·T_b + 2·(2 ln2/π)·B² + (R·T_b)² (IEEE Std 952 terms), and the turn-on bias prior σ₀
    (N,) rad/s (core/calibration_defaults.py; None: from the calibration and ``params``).
    ``defaulted``: sensors without calibrated drift; their drift allowance is at least one
    sample's white variance (an unknown drift and a step smaller than a sample's noise look alike).
    The motion allowance's scale-factor tolerance: from the calibrated residual gain error when
    there is one (core/gain_residual.py), else ``fault_scale_factor_tolerance``."""
    if bias_prior is None:
        bias_prior = turn_on_bias_stddev(cal, params.initial_bias_stddev)
    tb = params.fault_baseline_s
    B = np.array([s.gyro.bias_instability for s in cal.sensors])
    Rr = np.array([s.gyro.rate_ramp for s in cal.sensors])
    drift = (model.K_eff ** 2 * tb + 2 * FLICKER * B ** 2 + (Rr * tb) ** 2).max(axis=1)
    rate = np.array([s.rate_hz for s in cal.sensors], float)
    white = np.sqrt(np.einsum('naa->na', model.R) / rate[:, None])
    for i in defaulted:
        drift[i] = max(drift[i], float(np.max(np.diag(model.R[i]))))
    return FaultDetector(model.rot, white, rate, drift,
                         np.array([s.gyro.quantization for s in cal.sensors]), fault_config(cal, params),
                         bias_prior=bias_prior)
