"""Fault detection bars (issue 6), on simulations with injected faults.

    python bench/faults.py [--clean-hours 1.0] [--quick]

Prints, per fault type (injected into one sensor of a 4-gyro 400 Hz static array, from 20 s to
40 s of a 60-s run): the detection delay in samples of the faulty sensor, the RMS error of the
fused rate during the fault next to the fault-free fused run and the plain mean (which the fault
corrupts), and whether the sensor was readmitted after the fault. Then the false exclusions per
hour on clean 4-sensor 400 Hz and 16-sensor 100 Hz data (``--clean-hours`` of each, in 10-min
runs), and the detector's cost (filter time with / without it: the ratio to the same-run baseline).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from virtual_gyro.core.engine import FusionEngine  # noqa: E402
from virtual_gyro.core.faults import FAULT_KINDS, inject_fault  # noqa: E402
from virtual_gyro.core.fusion_params import FusionParams  # noqa: E402
from virtual_gyro.core.model import calibration_from_simulation  # noqa: E402
from virtual_gyro.core.offline import fuse_all  # noqa: E402
from virtual_gyro.core.simulator import SimulationConfig, simulate_array  # noqa: E402

T0, T1 = 20.0, 40.0
FAULTY = 2


def truth_at(sim, stamps: np.ndarray) -> np.ndarray:
    t = sim.truth.stamp_ns.astype(float)
    return np.stack([np.interp(stamps.astype(float), t, sim.truth.gyro[:, a]) for a in range(3)], axis=1)


def inject(sim, kind: str, sensor: int = FAULTY) -> tuple[list, int, dict]:
    """Copy of the sensors with fault ``kind`` in ``sensor`` over [T0, T1); (series, onset index, params)."""
    ser = list(sim.sensors)
    s = ser[sensor]
    sc = calibration_from_simulation(sim).sensors[sensor]
    sig = float(sc.gyro.noise_density[0] * np.sqrt(sc.rate_hz))
    kw = {'gyro_range_rad_s': 0.5} if kind == 'saturation' else {}
    g = inject_fault(s.gyro, s.stamp_ns, kind, T0, T1, sig, gyro_range=0.5, rate_hz=sc.rate_hz)
    t = (s.stamp_ns - s.stamp_ns[0]) * 1e-9
    k0 = int(np.flatnonzero(t >= T0)[0])
    ser[sensor] = replace(s, gyro=g)
    return ser, k0, kw


def plain_mean(eng: FusionEngine, series: list) -> tuple[np.ndarray, np.ndarray]:
    """The plain mean of the bias-corrected body-frame readings per epoch (a synchronous array)."""
    z = [(s.gyro - eng.gyro_bias[i]) @ eng.model.rot[i].T for i, s in enumerate(series)]
    m = min(len(x) for x in z)
    return series[0].stamp_ns[:m], np.mean([x[:m] for x in z], axis=0)


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(x ** 2, axis=1)))) if np.isfinite(x).all() else float('nan')


def offset(x: np.ndarray) -> float:
    """|mean error| over the fault (the systematic part a fault adds)."""
    return float(np.linalg.norm(np.mean(x, axis=0))) if np.isfinite(x).all() else float('nan')


def fault_runs(n: int = 4, rate: float = 400.0, seed: int = 3) -> list[dict]:
    cfg = SimulationConfig.from_dict({'duration_s': 60.0}, sensor_count=n, rate_hz=rate)
    sim = simulate_array(cfg, seed=seed)
    cal = calibration_from_simulation(sim)
    eng = FusionEngine(cal, FusionParams())
    clean = fuse_all(eng, sim.sensors)
    rows = []
    for kind in FAULT_KINDS:
        ser, k0, kw = inject(sim, kind)
        eng = FusionEngine(cal, FusionParams(**kw))
        out = fuse_all(eng, ser)
        onset = int(ser[FAULTY].stamp_ns[k0])
        ev = [(t, w) for t, i, w in eng.faults.events if i == FAULTY and t >= onset]
        first = ev[0] if ev else None
        delay = int(round((first[0] - onset) * 1e-9 * rate)) if first else None
        inside = (out.stamp_ns >= onset) & (out.stamp_ns < onset + int((T1 - T0) * 1e9))
        err = out.omega[inside] - truth_at(sim, out.stamp_ns[inside])
        cin = (clean.stamp_ns >= onset) & (clean.stamp_ns < onset + int((T1 - T0) * 1e9))
        err_clean = clean.omega[cin] - truth_at(sim, clean.stamp_ns[cin])
        ts, pm = plain_mean(eng, ser)
        pin = (ts >= onset) & (ts < onset + int((T1 - T0) * 1e9))
        err_pm = pm[pin] - truth_at(sim, ts[pin])
        h = eng.health()['sensors'][FAULTY]
        rows.append({'fault': kind, 'first': first[1] if first else 'none', 'delay': delay,
                     'rms_fused': rms(err), 'rms_clean': rms(err_clean), 'rms_mean': rms(err_pm),
                     'off_fused': offset(err), 'off_clean': offset(err_clean), 'off_mean': offset(err_pm),
                     'finite': bool(np.isfinite(out.omega).all() and np.isfinite(out.omega_cov).all()),
                     'state_end': h['fault'], 'exclusions': h['exclusions'],
                     'rejected': h['rejected_samples'] + h['saturated_samples'] + h['nonfinite']})
    return rows


def two_sensor_run(seed: int = 5) -> dict:
    cfg = SimulationConfig.from_dict({'duration_s': 60.0}, sensor_count=2, rate_hz=400.0)
    sim = simulate_array(cfg, seed=seed)
    cal = calibration_from_simulation(sim)
    ser, k0, _ = inject(sim, 'bias_step', sensor=1)
    eng = FusionEngine(cal, FusionParams())
    outs = []
    flagged = 0
    for a in range(0, len(ser[0]), 400):        # 1-s chunks, to read the flag as the node would
        part = [replace(s, stamp_ns=s.stamp_ns[a:a + 400], gyro=s.gyro[a:a + 400],
                        accel=s.accel[a:a + 400]) for s in ser]
        outs.append(fuse_all(eng, part))
        flagged += bool(eng.health()['filter']['unisolated_fault'])
    out = outs[0].concat(outs)
    onset = int(ser[1].stamp_ns[k0])
    inside = (out.stamp_ns >= onset + int(1e9)) & (out.stamp_ns < onset + int((T1 - T0) * 1e9))
    err = out.omega[inside] - truth_at(sim, out.stamp_ns[inside])
    sig = np.sqrt(np.einsum('kaa->ka', out.omega_cov[inside]))
    return {'flagged_seconds': flagged, 'fault_seconds': int(T1 - T0),
            'excluded': eng.health()['filter']['excluded_sensors'],
            'over_3sigma': float(np.mean(np.abs(err) > 3 * sig))}


def clean_false_alarms(n: int, rate: float, hours: float, seed0: int = 100) -> dict:
    seg = 600.0
    k = max(1, int(round(hours * 3600 / seg)))
    excl = rej = 0
    t_on = t_off = 0.0
    for r in range(k):
        cfg = SimulationConfig.from_dict({'duration_s': seg}, sensor_count=n, rate_hz=rate)
        sim = simulate_array(cfg, seed=seed0 + r)
        cal = calibration_from_simulation(sim)
        eng = FusionEngine(cal, FusionParams())
        t = time.process_time()
        fuse_all(eng, sim.sensors)
        t_on += time.process_time() - t
        if r == 0:
            eng0 = FusionEngine(cal, FusionParams(fault_detection=False))
            t = time.process_time()
            fuse_all(eng0, sim.sensors)
            t_off = time.process_time() - t
            t_on0 = t_on
        h = eng.health()['sensors']
        excl += sum(s['exclusions'] for s in h)
        rej += sum(s['rejected_samples'] for s in h)
        del sim
    return {'n': n, 'rate': rate, 'hours': k * seg / 3600, 'exclusions': excl, 'rejected': rej,
            'per_hour': excl / (k * seg / 3600), 'cpu_on': t_on0, 'cpu_off': t_off}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--clean-hours', type=float, default=1.0)
    ap.add_argument('--quick', action='store_true', help='clean runs of 10 min only')
    args = ap.parse_args()
    hours = 600 / 3600 if args.quick else args.clean_hours
    print('## Injected faults: 4 gyros, 400 Hz, sensor 2 faulty from 20 s to 40 s')
    print('error during the fault, rad/s: rms (|mean|) of the fused rate, of the fault-free fused run,'
          ' of the plain mean')
    print(f'{"fault":12s} {"first event":22s} {"delay[samples]":>14s} {"fused":>19s} '
          f'{"fault-free":>19s} {"plain mean":>19s}  end state / exclusions / dropped')
    for r in fault_runs():
        print(f'{r["fault"]:12s} {r["first"]:22s} {str(r["delay"]):>14s} '
              f'{r["rms_fused"]:9.3e} ({r["off_fused"]:7.1e}) {r["rms_clean"]:9.3e} ({r["off_clean"]:7.1e}) '
              f'{r["rms_mean"]:9.3e} ({r["off_mean"]:7.1e})  {r["state_end"]} / {r["exclusions"]} / '
              f'{r["rejected"]}{"" if r["finite"] else "  NON-FINITE OUTPUT"}')
    r2 = two_sensor_run()
    print(f'\n## 2 gyros, 1.5σ bias step in sensor 1: detected, not isolated: flag set in '
          f'{r2["flagged_seconds"]} of the {r2["fault_seconds"]} fault seconds; excluded: '
          f'{r2["excluded"] or "none"}; |error| > 3σ (inflated covariance) in '
          f'{100 * r2["over_3sigma"]:.2f}% of the estimates')
    print('\n## False exclusions on clean data (threshold χ²₃ at p = 1e-9 per sample and test)')
    for n, rate in ((4, 400.0), (16, 100.0)):
        c = clean_false_alarms(n, rate, hours)
        print(f'{n:2d} gyros × {rate:.0f} Hz, {c["hours"]:.2f} h: {c["exclusions"]} exclusions '
              f'({c["per_hour"]:.2f}/h; bar ≤ 1/h), {c["rejected"]} single samples rejected; '
              f'filter CPU with detection {c["cpu_on"]:.1f} s vs without {c["cpu_off"]:.1f} s '
              f'(ratio {c["cpu_on"] / max(c["cpu_off"], 1e-9):.2f}) per 10 min')
    return 0


if __name__ == '__main__':
    sys.exit(main())
