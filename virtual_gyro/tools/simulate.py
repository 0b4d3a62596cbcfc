"""``simulate``: a synthetic gyro array (IEEE Std 952 error terms) written as a rosbag2.

A command-line shell over :mod:`virtual_gyro.core.simulator`. With no options it writes the paper's
Table 1 array: 16 static gyros at 100 Hz for 3600 s, N = 0.36 °/√h, B = 7.5 °/h,
K = 27 °/h/√h, R = 34 °/h².

Output ``OUT/`` is a rosbag2 directory (MCAP, zstd chunks; or SQLite3): sensors on
``/imu0/data`` … with frame_id ``imu0`` …, the truth on ``/truth/imu`` (frame ``base_link``). The
sidecar ``OUT/simulation.yaml`` (inside the bag directory, so it travels with the bag; rosbag2
readers ignore it) records the seed, the config in SI (``simulate --config OUT/simulation.yaml``
reproduces the run) and the exact per-sensor parameters in SI and in datasheet units.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from virtual_gyro.atomic import atomic_path
from virtual_gyro.cli import run
from virtual_gyro.core.simulator import (
    SimulatedArray,
    SimulationConfig,
    sensor_truth_to_dict,
    simulate_array,
)
from virtual_gyro.core.units import from_si
from virtual_gyro.errors import UserError
from virtual_gyro.yaml_io import read_yaml

PROG = 'simulate'
SIDECAR_NAME = 'simulation.yaml'
SIDECAR_FORMAT = 'virtual_gyro/simulation'

CONVENTIONS = {
    'rotation': 'quaternion [w, x, y, z], TF body -> sensor: omega_body = R(q) * y_sensor',
    'sample_time': 'true sampling instant t_k = phase_s + k / rate_hz after start_time_s (body clock)',
    'header_stamp': 'start + t_k - time_offset_s + N(0, jitter_s^2): header stamp + time_offset_s '
                    '= body time of the sample, up to jitter',
    'log_time': 'start + t_k + latency_s (the bag log / receive time)',
    'rate_ramp_slope': 'signed ramp of each axis (rad/s^2); |slope| = rate_ramp',
    'turn_on_bias_value': 'the constant bias drawn for this run; turn_on_bias is its 1-sigma',
    'units': 'SI inside (rad, rad/s, rad/s/sqrt(Hz), rad/s^2/sqrt(Hz), rad/s^2, m/s^2); '
             '*_datasheet blocks repeat them in the unit named in each key',
}


def sidecar_path(bag: str | Path) -> Path:
    """Where ``simulate`` puts the sidecar of bag directory ``bag``."""
    return Path(bag) / SIDECAR_NAME


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a simulate config YAML (or a previous run's sidecar) as a mapping."""
    p = Path(path)
    doc = read_yaml(p, 'config file')
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise UserError(f'{p}: expected a YAML mapping of simulate settings')
    if doc.get('format') == SIDECAR_FORMAT:
        doc = doc.get('config') or {}
    return doc


def sidecar_dict(sim: SimulatedArray) -> dict[str, Any]:
    """Everything the run used: seed, config (SI) and the exact per-sensor parameters."""
    cfg = sim.config
    return {
        'format': SIDECAR_FORMAT,
        'version': 1,
        'seed': int(sim.seed),
        'config': {**cfg.to_dict(), 'seed': int(sim.seed)},
        'truth': {'topic': sim.truth.topic, 'frame_id': sim.truth.frame_id,
                  'rate_hz': float(cfg.truth_rate_hz or max(s.rate_hz for s in cfg.sensors)),
                  'messages': len(sim.truth)},
        'sensors': [{**sensor_truth_to_dict(p), 'messages': len(s)}
                    for p, s in zip(sim.params, sim.sensors, strict=True)],
        'conventions': CONVENTIONS,
    }


def _fmt(v: np.ndarray, unit: str, digits: int = 3) -> str:
    x = np.asarray(from_si(v, unit), dtype=float)
    if np.allclose(x, x[0], rtol=1e-9, atol=0.0):
        return f'{x[0]:.{digits}g}'
    return '/'.join(f'{e:.{digits}g}' for e in x)


def noise_table(sim: SimulatedArray) -> str:
    """Per-sensor truth parameters in the paper's units (x/y/z where the axes differ)."""
    rows = [['sensor', 'rate Hz', 'N °/√h', 'B °/h', 'K °/h/√h', 'R °/h²', 'Q arcsec', 'msgs', 'dropped']]
    for p, s in zip(sim.params, sim.sensors, strict=True):
        g = p.config.gyro
        rows.append([p.name, f'{p.config.rate_hz:.6g}', _fmt(g.noise_density, 'deg_per_sqrt_h'),
                     _fmt(g.bias_instability, 'deg_per_h'), _fmt(g.random_walk, 'deg_per_h_per_sqrt_h'),
                     _fmt(g.rate_ramp, 'deg_per_h2'), _fmt(g.quantization, 'arcsec'), str(len(s)),
                     str(p.dropped)])
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    lines = ['  '.join(cell.ljust(w) if c == 0 else cell.rjust(w)
                       for c, (cell, w) in enumerate(zip(r, widths, strict=True))) for r in rows]
    lines.insert(1, '-' * len(lines[0]))
    rho = sim.config.random_walk_correlation
    off = rho[:, ~np.eye(sim.config.n, dtype=bool)]
    rho_txt = (f'{off.min():.3g}..{off.max():.3g}' if off.size and off.min() != off.max()
               else f'{off.flat[0]:.3g}' if off.size else 'n/a')
    lines.append(f'profile {sim.config.profile.kind}, {sim.config.duration_s:g} s, seed {sim.seed}, '
                 f'rate-random-walk correlation rho = {rho_txt}')
    return '\n'.join(lines)


#: resident memory per simulated sensor sample, measured on the default run (arrays + bag writer)
_BYTES_PER_SAMPLE = 160


def _check_memory(cfg: SimulationConfig) -> None:
    samples = sum(s.duration_samples(cfg.duration_s) for s in cfg.sensors)
    try:
        phys = os.sysconf('SC_PHYS_PAGES') * os.sysconf('SC_PAGE_SIZE')
    except (ValueError, OSError, AttributeError):
        return
    need = samples * _BYTES_PER_SAMPLE
    if need > phys:
        raise UserError(f'{samples:.3g} samples need about {need / 2**30:.0f} GiB, more than this machine '
                        f'has ({phys / 2**30:.0f} GiB); shorten --duration or use fewer --sensors')


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog=PROG,
        description='Simulate a redundant gyro array (IEEE Std 952 noise terms) into a rosbag2. '
                    'Defaults: the paper\'s Table 1 array (16 static gyros, 100 Hz, 3600 s, '
                    'N = 0.36 deg/sqrt(h), B = 7.5 deg/h, K = 27 deg/h/sqrt(h), R = 34 deg/h^2).',
        epilog=f'Writes OUT/ (a rosbag2 directory) and the sidecar OUT/{SIDECAR_NAME} with every '
               'parameter and the seed. Flags override the config file.')
    ap.add_argument('out', metavar='OUT', help='output rosbag2 directory')
    ap.add_argument('--sensors', type=int, metavar='N', help='number of gyros (default 16)')
    ap.add_argument('--duration', type=float, metavar='S', help='length in seconds (default 3600)')
    ap.add_argument('--rate', type=float, metavar='HZ', help='sample rate of every sensor (default 100)')
    ap.add_argument('--seed', type=int, metavar='S', help='random seed (default: the config\'s, else 0)')
    ap.add_argument('--profile', metavar='static|dynamic|FILE.csv',
                    help='truth angular velocity: static, dynamic (sum of sinusoids) or a CSV with '
                         'columns t, wx, wy, wz (s, rad/s; or e.g. wx_deg_per_s)')
    ap.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                    help='rosbag2 storage (default mcap, zstd-compressed chunks)')
    ap.add_argument('--config', metavar='FILE',
                    help='YAML config (see config/simulate_*.yaml), or a previous run\'s sidecar')
    ap.add_argument('--quiet', action='store_true', help='do not print the noise table')
    return ap


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f'{out}: exists and is not a directory (a rosbag2 is a directory)')
    if out.is_dir() and any(out.iterdir()) and not (out / 'metadata.yaml').is_file():
        raise UserError(f'{out}: exists and is not a rosbag2 directory; refusing to replace it')


def _main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.sensors is not None and args.sensors < 1:
        raise UserError(f'--sensors must be >= 1, got {args.sensors}')
    if args.seed is not None and args.seed < 0:
        raise UserError(f'--seed must be >= 0, got {args.seed}')
    doc = load_config_file(args.config) if args.config else {}
    cfg = SimulationConfig.from_dict(doc, args.config, sensor_count=args.sensors,
                                     duration_s=args.duration, rate_hz=args.rate,
                                     profile=args.profile, seed=args.seed)
    out = Path(args.out)
    _check_out(out)
    # imported here so that the core stays usable (and `--help` fast) without the bag writer
    from virtual_gyro.io.bag import write_imu_bag

    _check_memory(cfg)
    try:
        sim = simulate_array(cfg)
    except MemoryError:
        raise UserError('out of memory; shorten --duration or use fewer --sensors') from None
    text = yaml.safe_dump(sidecar_dict(sim), sort_keys=False, default_flow_style=None, width=120)
    with atomic_path(out) as tmp:
        write_imu_bag(tmp, [*sim.sensors, sim.truth], storage=args.storage)
        sidecar_path(tmp).write_text(text)
    if not args.quiet:
        print(noise_table(sim))
        print(f'wrote {out} ({args.storage}; {sum(len(s) for s in sim.sensors)} sensor messages, '
              f'{len(sim.truth)} truth) and {sidecar_path(out)}')
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``simulate``: one-line errors (exit 2), no tracebacks."""
    return run(_main, PROG, argv)


if __name__ == '__main__':
    sys.exit(main())
