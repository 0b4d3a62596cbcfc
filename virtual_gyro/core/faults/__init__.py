"""Fault detection and isolation (FDI) of the array's gyros, ahead of the Kalman filter. Pure numpy.

Every sample that reaches :meth:`FusionEngine.process` passes :meth:`FaultDetector.screen`, in the
engine's (body stamp, sensor) order, so offline and live take the same decisions. A rejected sample
never enters the filter; an excluded sensor simply changes the measurement pattern.

**Leave-one-out residual** (a parity-space residual). For sample k of sensor i, in the body frame
z_i = R_i (y_i − b_i,cal), the others' prediction is their inverse-variance mean

    ẑ_¬i = (Σ_{j≠i} Λ_j)⁻¹ Σ_{j≠i} Λ_j z_j,    Λ_j = (R_j diag(N_w,j²·rate_j) R_jᵀ)⁻¹,

over the latest accepted sample of every other *active* sensor with stamp ≤ t_k (the same epoch
included); N_w² = N² + 2Q²·rate is the per-sample white variance of angle random walk and
quantization (the filter's R). r = z_i − ẑ_¬i has covariance C = Λ_i⁻¹ + (Σ_{j≠i} Λ_j)⁻¹ +
(max(α_max, |α̂|)·age)²·I (age = the oldest other sample's lag: 0 for a synchronous array). The
faulty sensor cannot hide by dragging the estimate: the filter's state is not used.

**Motion allowance.** Real gyros differ in scale factor, axis alignment and lag, so in motion the
residual carries m = s_f·|ẑ| + τ_d·|α̂| that no noise model holds (on the real MIMU4444 board:
up to ~100σ in hand-held motion). Each test adds m²·I to its covariance (the window test the
window mean of m: a scale-factor offset does not average out). s_f = ``scale_factor_tolerance``
(from the calibrated residual gain error when there is one: core/gain_residual.py),
τ_d = ``timing_tolerance_s``, α̂ = the change of ẑ since the sensor's previous sample over its
interval; |ẑ|² and |Δẑ|² count only beyond 9× their own noise, so a static array gets m = 0 and
keeps its full sensitivity. In motion a fault must exceed about χ²₃(p)^½·m to be seen.

**Baseline.** Each sensor's residual has a slowly varying mean (bias differences, g-sensitivity):
an exponential mean over ``fault_baseline_s``, updated only by accepted samples of an 'ok' sensor
whose m² ≤ tr(C)/(3W) (frozen in motion and while not ok). Both tests use e = r − baseline.

Tests (thresholds: the χ²(3) upper tail at ``fault_false_alarm_probability`` p per sample and test;
the overlapping windows are correlated, so p × samples/h is an upper bound on false alarms):

- *spike*: eᵀ(C + m²I)⁻¹e > χ²₃(p) → the sample is rejected (delay 0). ``fault_spike_count`` rejections
  within ``fault_window_samples`` samples of that sensor → the sensor is excluded ('spikes').
  In an epoch with several failing samples only the largest is rejected, then the others are
  re-tested without it.
- *bias step / ramp* (windowed): d = mean of the last W = ``fault_window_samples`` residuals − the
  baseline, with covariance C/W + C/(2·T_b·rate) + (window mean of m)²·I + the calibrated drift
  over T_b (K_eff²·T_b + 2·(2 ln2/π)·B² + (R·T_b)², IEEE Std 952 terms, ×(1 + 1/(n−1)));
  dᵀΣ⁻¹d > χ²₃(p) → excluded ('bias').
  A step s is excluded after ≤ χ²₃(p)^½·σ_r·√W / |s| samples (≤ W when |s| ≥ χ²₃(p)^½·σ_r/√W).
- *stuck*: ``fault_stuck_samples`` identical consecutive readings (all 3 axes) → excluded ('stuck').
- *saturation*: any axis |y| ≥ ``gyro_range_rad_s`` → the sample is rejected; ``fault_saturation_
  samples`` in a row → excluded ('saturated').
- NaN/Inf never reach the detector (the engine drops and counts them).

**Readmission (hysteresis)**: an excluded sensor keeps being tested against the active ones; it is
taken back after ``fault_readmit_samples`` consecutive samples with the window statistic below
χ²₃(``fault_readmit_probability``), no repeat and no saturation. Its filter bias state is kept; its
covariance grew by the bias random walk while it was out, so it re-converges by itself.

**Isolation needs ≥ 3 active sensors.** With 2 the residuals of both are the same difference: a
spike or bias fault is *detected but not isolated* — both are kept and marked 'suspect' (their
baselines frozen), ``health()['filter']['unisolated_fault']`` names the test, and the published
covariance is inflated by d² per axis (d = the window discrepancy, a spike's r: with one faulty
sensor the fused error is at most |d|) until both are consistent again (the readmission rule).
Stuck, saturated and NaN sensors are self-evident and still excluded.

Per-sensor health (``FaultDetector.health``): ``fault`` ('ok' | 'excluded' | 'suspect'),
``fault_reason`` ('spikes', 'bias', 'stuck', 'saturated', 'nonfinite'; 'spike'/'bias' for suspect),
``excluded_since_ns`` (body stamp; -1 when ok), ``exclusions``, ``rejected_samples`` (spikes),
``saturated_samples``.

Cost: the matrices depend only on the set of active sensors and are cached per set. Two paths run
the same stages: a call with at most one sample per sensor (the live node's one-epoch calls) takes
the one-epoch path, vectorized over the sensors; any other block takes the block path, one pass
per sensor. Both take the same decisions with the same numbers (tested).

Layout: :mod:`.records` (the parameters, status names and the stages' named records),
:mod:`.numerics` (kernels), :mod:`.stages` (samples → runs → gather → residuals → motion
allowance → covariances → baseline → tests → decision), :mod:`.commit` (the state update),
:mod:`.detector` (:class:`FaultDetector`: its two paths, the quiet epoch, events), :mod:`.inject`
(fault injection for benches and tests).
"""

from virtual_gyro.core.faults.detector import FaultDetector
from virtual_gyro.core.faults.inject import FAULT_KINDS, inject_fault
from virtual_gyro.core.faults.numerics import ewma_fixed as _ewma_fixed
from virtual_gyro.core.faults.records import EXCLUDED, OK, STATUS_NAMES, SUSPECT, DetectorState, FaultConfig

__all__ = ['EXCLUDED', 'FAULT_KINDS', 'OK', 'STATUS_NAMES', 'SUSPECT', 'DetectorState', 'FaultConfig',
           'FaultDetector', '_ewma_fixed', 'inject_fault']
