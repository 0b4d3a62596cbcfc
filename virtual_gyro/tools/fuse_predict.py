"""``fuse_bag predict``: the expected Allan deviation and bias stability of the virtual gyro from
a calibration, before building the array (steady-state Riccati, :mod:`virtual_gyro.core.predict`)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

import numpy as np

from virtual_gyro.core import array_mean
from virtual_gyro.core.calibration import Calibration, load_calibration
from virtual_gyro.core.fusion_params import FusionParams
from virtual_gyro.core.predict import predict
from virtual_gyro.core.units import from_si
from virtual_gyro.errors import UserError
from virtual_gyro.tools.fuse_bag import PROG, load_params

#: the record length of the bias stability without one from the calibration (s)
DEFAULT_DURATION_S = 3600.0


def build_predict_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=f'{PROG} predict',
        description='Expected Allan deviation and bias stability of the virtual gyro, from the '
                    'steady-state Riccati solution (before building the array).')
    ap.add_argument('--calibration', required=True, metavar='CAL.yaml')
    ap.add_argument('--sensors', type=int, metavar='N',
                    help='array size (default: the calibration\'s; others are cycled)')
    ap.add_argument('--omega-noise-density', type=float, metavar='Q',
                    help='ω process noise, rad/s^2/sqrt(Hz) (default: --params, else 0.1)')
    ap.add_argument('--params', metavar='FUSION.yaml', help='fusion parameters')
    ap.add_argument('--duration', type=float, metavar='S',
                    help='record length for the bias stability (default: the calibration record\'s '
                         'where it measured its array mean, else 3600 s)')
    ap.add_argument('--target-deg-per-h', type=float, metavar='X',
                    help='also find the smallest array (2..128 sensors like the calibration\'s) whose '
                         'predicted 1-s bias stability is <= X °/h on every axis')
    return ap


def predict_main(argv: Sequence[str]) -> int:
    """``fuse_bag predict ...``: the table, and with ``--target-deg-per-h`` the smallest array."""
    args = build_predict_parser().parse_args(argv)
    cal = load_calibration(args.calibration)
    params = load_params(args.params)
    q = params.omega_density() if args.omega_noise_density is None else args.omega_noise_density
    # a still array: the adaptive bandwidth sits at the bottom of its ladder (core/bandwidth.py)
    drive = params.drive_density() if params.drive_density() is not None else params.drive_range()[0]
    if not (math.isfinite(q) and q > 0):
        raise UserError(f'--omega-noise-density must be > 0, got {q:g}')
    if args.sensors is not None and args.sensors < 2:
        raise UserError(f'--sensors must be >= 2, got {args.sensors}')
    am = array_mean.from_extra(cal.extra)
    if args.duration is None:
        args.duration = am.duration_s if am is not None else DEFAULT_DURATION_S
    if not args.duration > 0:
        raise UserError(f'--duration must be > 0, got {args.duration:g}')
    pr = predict(cal, q, args.sensors, duration_s=args.duration, mode=params.model_mode,
                 fold_bias_instability=params.fold_bias_instability,
                 use_white_correlation=params.use_white_correlation, rate_model=params.rate_model,
                 drive_density=drive)
    dh = _deg_per_h
    print(f'virtual gyro of {pr.n_sensors} sensors at {pr.rate_hz:g} Hz, omega_noise_density = {q:g} '
          f'rad/s^2/sqrt(Hz) (steady-state Riccati; values per body axis x/y/z, °/h)')
    print(f'{"tau s":>10}{"ADEV x":>12}{"ADEV y":>12}{"ADEV z":>12}{"white only":>12}')
    for k, t in enumerate(pr.tau):
        a = dh(pr.adev[k])
        print(f'{t:>10.4g}{a[0]:>12.4g}{a[1]:>12.4g}{a[2]:>12.4g}{dh(pr.adev_white[k]).mean():>12.4g}')
    for w, v in pr.bias_stability.items():
        b = dh(v)
        print(f'bias stability ({w:g} s windows, {pr.duration_s:g} s record): '
              f'{b[0]:.4g} / {b[1]:.4g} / {b[2]:.4g} °/h')
    if pr.drift_measured:
        b = dh(pr.bias_stability_model[1.0])
        print(f'  (the drift of the calibration\'s own record, its array mean measured; expected over '
              f'records from the drift terms: {b[0]:.4g} / {b[1]:.4g} / {b[2]:.4g} °/h at 1 s)')
    nd = np.asarray(from_si(pr.white_density, 'deg_per_sqrt_h'))
    kc = np.asarray(from_si(pr.drift['random_walk'], 'deg_per_h_per_sqrt_h'))
    print(f'fused N = {nd.mean():.4g} °/√h, common-mode K_c = {kc.mean():.4g} °/h/√h, '
          f'B_c = {dh(pr.drift["bias_instability"]).mean():.4g} °/h')
    bw = pr.bandwidth_hz[0]
    bw_txt = f'{bw:.4g} Hz' if math.isfinite(bw) else f'beyond Nyquist ({pr.rate_hz / 2:g} Hz)'
    print(f'output bandwidth (-3 dB): {bw_txt}; lag behind a ramp: {pr.lag_s.mean() * 1e3:.4g} ms '
          f'(ramp error = angular acceleration x lag); steady-state σ_ν = '
          f'{dh(pr.omega_stddev).mean():.4g} °/h')
    if args.target_deg_per_h is not None:
        if not (math.isfinite(args.target_deg_per_h) and args.target_deg_per_h > 0):
            raise UserError(f'--target-deg-per-h must be > 0, got {args.target_deg_per_h:g}')
        _smallest_array(cal, q, args, params, drive)
    return 0


def _smallest_array(cal: Calibration, q: float, args: argparse.Namespace, params: FusionParams,
                    drive: float) -> None:
    """The smallest array (2..128) whose predicted 1-s bias stability is ≤ the target on every axis:
    doubling, then bisection (the bias stability falls with N). A plan for new records: the drift
    terms' expectation throughout, not the calibration record's measured drift."""
    kw = dict(duration_s=args.duration, record_drift=False, mode=params.model_mode,
              fold_bias_instability=params.fold_bias_instability,
              use_white_correlation=params.use_white_correlation, rate_model=params.rate_model,
              drive_density=drive, tau=[1.0])

    def bs1(n: int) -> float:
        return float(_deg_per_h(predict(cal, q, n, **kw).bias_stability[1.0]).max())
    target = args.target_deg_per_h
    hi = 2
    while hi < 128 and bs1(hi) > target:
        hi = min(2 * hi, 128)
    lo = max(2, hi // 2)
    if bs1(hi) > target:
        print(f'target {target:g} °/h: not reached with {hi} sensors '
              f'({bs1(hi):.4g} °/h; the common-mode drift over the record sets a floor)')
        return
    while lo < hi:
        mid = (lo + hi) // 2
        if bs1(mid) <= target:
            hi = mid
        else:
            lo = mid + 1
    print(f'target {target:g} °/h (1-s bias stability): {lo} sensors ({bs1(lo):.4g} °/h)')


def _deg_per_h(v: np.ndarray) -> np.ndarray:
    return np.asarray(from_si(v, 'deg_per_h'))
