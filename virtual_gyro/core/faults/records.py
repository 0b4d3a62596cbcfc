"""The detector's named records: its parameters, the status names, the matrices cached per set of
active sensors, and what each stage of :mod:`~virtual_gyro.core.faults.stages` hands to the next.

Row arrays have one row per sample of the block being screened (B rows, in (body stamp, sensor)
order); "per sensor" arrays have N rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

OK, EXCLUDED, SUSPECT = 0, 1, 2
STATUS_NAMES = {OK: 'ok', EXCLUDED: 'excluded', SUSPECT: 'suspect'}


@dataclass(frozen=True)
class FaultConfig:
    """The detector's parameters (SI); the ``fault_*`` fields of FusionParams."""

    enabled: bool = True
    false_alarm_probability: float = 1e-9
    window_samples: int = 100
    baseline_s: float = 60.0
    spike_count: int = 3
    stuck_samples: int = 0          # 0: derived from the calibrated quantization (≥ 10)
    saturation_samples: int = 5
    readmit_samples: int = 200
    readmit_probability: float = 0.01
    max_angular_accel: float = 10.0  # rad/s²: the motion allowance between asynchronous samples
    scale_factor_tolerance: float = 0.02  # the residual allowed per rad/s of rate (scale factor, axes)
    timing_tolerance_s: float = 0.002     # s: the residual allowed per rad/s² (lag/bandwidth mismatch)
    gyro_range: float | None = None  # rad/s


class Entry(NamedTuple):
    """Per sensor i (N rows), for one set of active sensors; cached by the detector."""

    A: np.ndarray            # (N, 3, 3) (Σ_{j≠i} Λ_j)⁻¹: the covariance of the reference ẑ_¬i
    C: np.ndarray            # (N, 3, 3) the synchronous residual covariance Λ_i⁻¹ + A_i
    C_inv: np.ndarray        # (N, 3, 3) C⁻¹
    has_ref: np.ndarray      # (N,) bool: at least one other active sensor
    window_inv: np.ndarray   # (N, 3, 3) the inverse covariance of a full window's d, at rest
    tr_A: np.ndarray         # (N,) tr A
    tr_C: np.ndarray         # (N,) tr C


class Samples(NamedTuple):
    """Rows [k0, k1) of one :meth:`FaultDetector.screen` call and what is self-evident of them."""

    s: np.ndarray            # (B,) sensor index
    t: np.ndarray            # (B,) body stamp (ns)
    g: np.ndarray            # (B, 3) raw reading (sensor frame)
    z: np.ndarray            # (B, 3) body-frame reading z = R (y − b_cal)
    bad: np.ndarray          # (B,) NaN/Inf
    saturated: np.ndarray    # (B,) an axis at the gyro's range (counted as saturated)
    sat: np.ndarray          # (B,) saturated or bad: never used, in a row they exclude


class Runs(NamedTuple):
    """Per row: the run lengths ending at it and the sensor's sample counter."""

    rep: np.ndarray          # (B,) consecutive repeats of the previous reading (stuck test)
    sat: np.ndarray          # (B,) consecutive saturated / non-finite samples
    cnt: np.ndarray          # (B,) the sensor's samples so far, this one included


@dataclass
class BlockIndex:
    """The block path's per-sensor bookkeeping: its rows, and each sensor's baseline updates over
    its window rows when nothing interrupts the block (the commit's result, computed once by the
    baseline stage)."""

    rows: list[np.ndarray]                  # per sensor: its rows, in order
    base_after: dict[int, tuple[np.ndarray, BaselineUpdates]] = field(default_factory=dict)


class Gathered(NamedTuple):
    """The others' latest readings as of each row, reduced to what the reference needs."""

    ent: Entry | None        # the cached matrices when every row has the same active set
    A: np.ndarray | None     # (B, 3, 3) (Σ_{j≠i} Λ_j)⁻¹ (None: the reference is already in ``ref``)
    has_ref: np.ndarray      # (B,) bool
    age: np.ndarray          # (B,) s: the oldest other reading's lag (0: synchronous)
    info_z: np.ndarray | None  # (B, 3) Σ_{j≠i} Λ_j z_j
    ref: np.ndarray | None   # (B, 3) ẑ_¬i, when the gather computed it directly


class Residuals(NamedTuple):
    """The leave-one-out reference ẑ_¬i = A Σ_{j≠i} Λ_j z_j and the residual r = z − ẑ_¬i."""

    ent: Entry | None
    A: np.ndarray | None
    has_ref: np.ndarray
    tr_A: np.ndarray         # (B,) tr Cov ẑ_¬i
    age: np.ndarray
    sync: bool               # no row uses an older reading (age 0 everywhere)
    ref: np.ndarray          # (B, 3)
    r: np.ndarray            # (B, 3)


class Motion(NamedTuple):
    """The motion allowance m² = (s_f·|ẑ|)² + (τ_d·|α̂|)² (0 without a reference), α̂², m."""

    m2: np.ndarray
    alpha2: np.ndarray
    m: np.ndarray


class Covariances(NamedTuple):
    """The residual covariance C (no motion term), (C + m²I)⁻¹, and which rows update the baseline."""

    C: np.ndarray            # (B, 3, 3)
    C_inv: np.ndarray        # (B, 3, 3) (C + m² I)⁻¹
    still: np.ndarray        # (B,) m² ≤ tr C / (3W)


class Baseline(NamedTuple):
    """Each row's baseline before it (its sensor's relative bias estimate) and its variance v_b
    (rad²/s², per axis; 0 once converged: :func:`~virtual_gyro.core.faults.stages.baseline_updates`)."""

    b: np.ndarray            # (B, 3)
    v: np.ndarray            # (B,)


class BaselineUpdates(NamedTuple):
    """One sensor's baseline updates over some of its rows: which rows, and after each of them
    the baseline, its variance and the count of still samples in it."""

    rows: np.ndarray         # (k,) row indices, ascending
    b: np.ndarray            # (k, 3)
    v: np.ndarray            # (k,)
    cnt: np.ndarray          # (k,)
    learnt: int = 0          # of them, the converging updates (the Kalman steps)


class SpikeTest(NamedTuple):
    """The per-sample test eᵀ(C + m²I)⁻¹e against χ²₃(p), e = r − baseline."""

    e: np.ndarray            # (B, 3)
    nis: np.ndarray          # (B,) the statistic (0 without a reference)
    spike: np.ndarray        # (B,) failing, usable samples
    first: int               # the first failing row when isolating, else B
    iso: bool                # ≥ 3 active sensors


class WindowTest(NamedTuple):
    """The window test dᵀΣ⁻¹d against χ²₃(p), d = window mean of r − baseline."""

    wn: np.ndarray           # (B,) the statistic (0 on rows outside the window)
    d: np.ndarray            # (B, 3)
    rows: np.ndarray | list[np.ndarray]   # the rows that enter the windows (block path: per sensor)


class Decision(NamedTuple):
    """The block's first event and where the commit stops (the start of the event's epoch)."""

    k: int                   # the event's row (B: none)
    kind: str                # 'spike', 'bias', 'stuck', 'saturated', 'nonfinite', 'readmit', 'suspect:…'
    e0: int                  # rows [0, e0) are committed
    status: np.ndarray       # (B,) each row's sensor status during the block
    good_run: np.ndarray     # (B,) consecutive consistent samples (readmission)


class Commit(NamedTuple):
    """What the commit carries into the per-sensor state: rows [0, e0) of a block."""

    s: np.ndarray
    t: np.ndarray
    g: np.ndarray
    z: np.ndarray
    r: np.ndarray            # residuals (the window ring and the baseline)
    ref: np.ndarray          # references (the next sample's motion allowance)
    has_ref: np.ndarray
    m: np.ndarray            # motion allowances (the window ring)
    still: np.ndarray        # rows that update the baseline
    usable: np.ndarray       # rows that become the sensor's latest reading
    saturated: np.ndarray    # rows counted as saturated
    rep_run: np.ndarray
    sat_run: np.ndarray
    good_run: np.ndarray
    cnt: np.ndarray
    win_rows: np.ndarray | list[np.ndarray]
    e0: int


@dataclass(frozen=True)
class DetectorState:
    """Everything :meth:`FaultDetector.screen` learned (per sensor: N rows), not its configuration,
    matrices or cache: what :meth:`FaultDetector.export_state` hands to another process
    (screen_ahead) and :meth:`FaultDetector.import_state` takes over. Picklable; its arrays are
    copies, never the detector's own."""

    status: np.ndarray       # (N,) OK / EXCLUDED / SUSPECT
    kept: np.ndarray         # (N,) suspect because most would be excluded (reason 'model')
    reason: tuple[str, ...]  # the test that excluded (or made suspect) each sensor; '' when ok
    since: np.ndarray        # (N,) body stamp of the exclusion (ns); -1 when ok
    exclusions: np.ndarray   # (N,) counters: exclusions, spike-rejected and saturated samples
    rejected: np.ndarray
    saturated: np.ndarray
    z_last: np.ndarray       # (N, 3) each sensor's latest usable body-frame reading, its stamp, heard of
    t_last: np.ndarray
    seen: np.ndarray
    ref_last: np.ndarray     # (N, 3) the previous reference ẑ_¬i, its stamp
    tref_last: np.ndarray
    ring: np.ndarray         # (N, W, 3) the window ring of residuals, (N, W) their motion allowances
    ring_m: np.ndarray
    rlen: np.ndarray         # (N,) ring fill and head
    rhead: np.ndarray
    rsum: np.ndarray         # (N, 3), (N,) the ring's running sums
    rsum_m: np.ndarray
    base: np.ndarray         # (N, 3) the residual baseline and its sample count
    base_cnt: np.ndarray
    base_var: np.ndarray     # (N,) the baseline's variance v_b while it converges (0 after)
    base_learnt: np.ndarray  # (N,) its converging updates so far
    t_screen: np.ndarray     # (N,) each sensor's latest screened body stamp (restarts: core/restarts.py)
    g_prev: np.ndarray       # (N, 3) the previous raw reading (stuck test)
    rep: np.ndarray          # (N,) run lengths: repeats, saturated, consistent (readmission)
    sat_run: np.ndarray
    good_run: np.ndarray
    spike_hist: tuple[np.ndarray, ...]   # per sensor: sample counters of its spikes in the window
    count: np.ndarray        # (N,) samples seen
    unisolated_alarms: int
    quiet_epochs: int
    inflation: np.ndarray    # (3,) the last published covariance inflation
    events: tuple[tuple[int, int, str], ...]   # (stamp, sensor, what), last 1000
