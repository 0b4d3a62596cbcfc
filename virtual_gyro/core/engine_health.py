"""The engine's health: typed records of :meth:`FusionEngine.health_record`. Pure Python.

:meth:`EngineHealth.as_dict` is the mapping ``FusionEngine.health()`` returns, the shape of
fuse_bag's report and of the node's /diagnostics values: ``{'sensors': [...], 'filter': {...}}``,
with the fields in the order declared here.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any


def _fields_dict(record: Any) -> dict[str, Any]:
    return {f.name: getattr(record, f.name) for f in fields(record)}


@dataclass(frozen=True)
class SensorHealth:
    """One sensor: the engine's counters, its input screening (fuse_all) and its fault state."""

    name: str
    topic: str
    samples_used: int          # samples that updated the filter
    dropped: int               # late, duplicate, NaN/Inf or zero-stamp samples (the order check)
    last_stamp_ns: int         # body stamp of its last order-checked sample; -1 before the first
    nis: float                 # mean normalized innovation squared per axis (≈ 1 when consistent)
    nonfinite: int             # NaN/Inf samples
    bad_stamps: int            # fuse_all's input screening: zero or negative stamps
    out_of_order: int          # ... messages sorted back into order
    duplicates: int            # ... (body stamp, sensor) repeats, kept once
    restarts: int              # ... stamps jumping back by more than reset_on_backwards_s
    fault: str                 # 'ok' | 'excluded' | 'suspect' (core/faults.py)
    fault_reason: str          # 'spikes', 'bias', 'stuck', 'saturated', 'nonfinite'; suspect: 'spike', 'bias'
    excluded_since_ns: int     # body stamp of the exclusion; -1 when ok
    exclusions: int
    rejected_samples: int      # spikes
    saturated_samples: int
    consistency: str = ''      # '' (the calibration fits) or 'drift' | 'white' | 'low' (core/consistency.py)
    consistency_nis: float = float('nan')    # the last still second's NIS per axis (≈ 1)
    consistency_mean: float = float('nan')   # its mean test (χ²(3) under the model)

    @property
    def excluded(self) -> bool:
        """Excluded by the fault detection (the filter does not use it)."""
        return self.fault == 'excluded'

    @property
    def suspect(self) -> bool:
        """In a fault that is detected but not isolated (2 active sensors): still used."""
        return self.fault == 'suspect'

    def as_dict(self) -> dict[str, Any]:
        return _fields_dict(self)


@dataclass(frozen=True)
class FilterHealth:
    """The filter as a whole: its covariance, the fast path, the fault detection, warnings."""

    p_trace: float
    omega_stddev: list[float]          # √diag P_νν, rad/s
    common_mode_bias_stddev: float     # σ_c, rad/s
    steady_state: bool                 # on the frozen periodic gains
    period_epochs: int
    exact_epochs: int
    fast_epochs: int
    model_mode: str
    weights_from: str
    fault_detection: bool
    fault_isolation: bool              # ≥ 3 sensors not excluded
    unisolated_fault: str              # '' or the test of a fault detected but not isolated
    unisolated_alarms: int
    excluded_sensors: list[str]
    suspect_sensors: list[str]
    resets: int                        # filter resets on stamps jumping back
    warnings: list[str]                # the last 10
    fault_events: list[str]            # the last 10, '<stamp> <sensor>: <what>'
    consistency: str = ''              # '' or the array's misfit: 'drift', 'white', 'low'
    consistency_nis: float = float('nan')    # the array's last still second's NIS per axis
    consistency_warnings: list[str] = field(default_factory=list)   # the misfit line said (once)

    def as_dict(self) -> dict[str, Any]:
        return _fields_dict(self)


@dataclass(frozen=True)
class EngineHealth:
    """Per-sensor records (calibration order) and the filter's."""

    sensors: list[SensorHealth]
    filter: FilterHealth

    def as_dict(self) -> dict[str, Any]:
        return {'sensors': [s.as_dict() for s in self.sensors], 'filter': self.filter.as_dict()}
