"""The IEEE Std 952 (Annex C) model of a gyro's Allan variance: its five terms and their τ-laws.

Linear in the squared coefficients ``c = [Q², N², B², K², R²]``::

    σ²(τ) = 3Q²/τ² + N²/τ + (2 ln2/π) B² + K² τ/3 + R² τ²/2

(quantization, angle random walk N, bias instability B, rate random walk K, rate ramp R).

Sinusoidal noise (Annex C), a tone of amplitude Ω₀ at f₀, adds Ω₀²·(sin²(πf₀τ)/(πf₀τ))²; for
samples every dt its exact form is :func:`sinusoid_avar`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

#: the flicker floor: bias instability B gives σ²(τ) = (2 ln2/π) B² (IEEE Std 952, Annex C;
#: 0.4413 = 0.664²)
FLICKER = 2.0 * math.log(2.0) / math.pi
#: the IEEE Std 952 terms, in the order of the model
TERM_KEYS = ('Q', 'N', 'B', 'K', 'R')
TERM_NAMES = ('quantization', 'noise_density', 'bias_instability', 'random_walk', 'rate_ramp')


def basis(tau: np.ndarray) -> np.ndarray:
    """(T, 5) columns of the IEEE Std 952 model: σ²(τ) = basis(τ) @ [Q², N², B², K², R²]."""
    tau = np.asarray(tau, dtype=float)
    return np.stack([3.0 / tau**2, 1.0 / tau, np.full_like(tau, FLICKER), tau / 3.0, tau**2 / 2.0], axis=-1)


def parse_terms(spec: str | Sequence[str] | None) -> tuple[str, ...]:
    """'N,K' or ['N', 'K'] -> ('N', 'K') in model order; None -> all five terms."""
    if spec is None:
        return TERM_KEYS
    items = spec.replace(' ', '').split(',') if isinstance(spec, str) else list(spec)
    items = [s.upper() for s in items if s]
    bad = [s for s in items if s not in TERM_KEYS]
    if bad or not items:
        raise ValueError(f'unknown Allan term(s) {bad or items}; choose from {",".join(TERM_KEYS)}')
    return tuple(k for k in TERM_KEYS if k in items)


def sinusoid_avar(tau: np.ndarray, dt: float, frequency_hz: float, amplitude: float) -> np.ndarray:
    """σ²(τ) of a sampled tone Ω₀·sin(2πf₀t + φ) (IEEE Std 952 Annex C sinusoidal noise), τ = m·dt:
    Ω₀²·sin⁴(πf₀τ)/(m·sin(πf₀dt))², the Annex C form Ω₀²·(sin²(πf₀τ)/(πf₀τ))² as dt → 0 (the
    mean of m samples of a tone is its value times sin(πf₀m·dt)/(m·sin(πf₀dt))). ``frequency_hz``
    is the frequency the samples hold (aliased into [0, 1/(2dt)])."""
    tau = np.asarray(tau, dtype=float)
    m = tau / dt
    x = math.pi * frequency_hz
    return amplitude**2 * np.sin(x * tau) ** 4 / (m * math.sin(x * dt)) ** 2
