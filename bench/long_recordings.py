#!/usr/bin/env python3
"""Long recordings: ``calibration_node`` and ``fuse_bag`` on 1 h against 4 h of the same array.

The paper's Table 1 array (config/simulate_table1.yaml: 16 gyros × 100 Hz), simulated once per length
with the installed ``simulate`` (``--dir``, reused when there). Every run is a child process: its wall
time and CPU time (user + system: less sensitive to the other sessions on a shared machine) per
sensor message and max RSS (``os.wait4``'s rusage of that child alone), the best of ``--repeat``
runs interleaved across the configurations. ``fuse_bag --smooth`` is a row of its own (the RTS
smoother in fixed-interval blocks, core/smoother_blocks.py). With ``--ab
TREE`` (a checkout with its own ``install/``, e.g. the main branch) the same runs of that tree's
executables on the 1-h bag follow in the same run, for the "no slower than before" ratio (and with
``--ab-4h`` on the 4-h bag too: 4-5 GB there). The load average is printed next to each row.

    python bench/long_recordings.py [--dir /tmp/vg_long] [--ab /work/main] [--ab-4h] [--repeat N]
                                    [--tools calibration_node fuse_bag 'fuse_bag --smooth'] [--hours 1 4]
                                    [--out FILE]
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'simulate_table1.yaml'
SENSORS = 16
TOOLS = ('calibration_node', 'fuse_bag', 'fuse_bag --smooth')
K_TRUTH_DEG_H_SQRT_H = 27.0      # the config's rate random walk K (parameter_spread 0: every sensor)


class Row(NamedTuple):
    tool: str
    tree: str
    hours: float
    wall_s: float
    cpu_s: float
    rss_gb: float
    load: float

    @property
    def msgs(self) -> int:
        return int(SENSORS * 100 * self.hours * 3600)


class Run(NamedTuple):
    wall_s: float
    cpu_s: float
    rss_gb: float


def exe(tree: Path, name: str) -> str:
    return str(tree / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro' / name)


def child(tree: Path, cmd: list[str]) -> Run:
    """Wall time, CPU time (user + system, s) and max RSS (GB) of one child process, in ``tree``'s
    environment (its env.sh: its own install on the Python path; the shell execs the command)."""
    t0 = time.perf_counter()
    shell = ['bash', '-c', f'. "{tree}/env.sh" >/dev/null && exec "$@"', 'bench']
    p = subprocess.Popen(shell + cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _pid, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors='replace') if p.stderr else ''
    if status != 0:
        sys.exit(f'{" ".join(cmd)} failed:\n{err[-2000:]}')
    return Run(wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1e6)


def bag(dirpath: Path, hours: float) -> Path:
    out = dirpath / f'table1_{hours:g}h'
    if not (out / 'metadata.yaml').is_file():
        child(ROOT, [exe(ROOT, 'simulate'), '--config', str(CONFIG), '--duration', str(hours * 3600),
                     '--quiet', str(out)])
    return out


def command(tool: str, tree: Path, label: str, hours: float, path: Path, work: Path) -> list[str]:
    cal = work / f'cal_this_{hours:g}h.yaml'
    smooth = ['--smooth'] if tool.endswith('--smooth') else []
    tag = 'smooth_' if smooth else ''
    if tool == 'calibration_node':
        return [exe(tree, tool), str(path), '-o', str(work / f'cal_{label}_{hours:g}h.yaml'), '--quiet']
    if not cal.exists():
        child(ROOT, [exe(ROOT, 'calibration_node'), str(path), '-o', str(cal), '--quiet'])
    return [exe(tree, 'fuse_bag'), str(path), str(work / f'fused_{tag}{label}_{hours:g}h'), '--calibration',
            str(cal), '--no-progress', *smooth]


def table(rows: list[Row]) -> str:
    lines = ['| tool | tree | bag | wall s | CPU s | CPU µs / message | wall µs / message | max RSS GB | '
             'load (1 min) |', '|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r.tool} | {r.tree} | {r.hours:g} h | {r.wall_s:.1f} | {r.cpu_s:.1f} | '
                     f'{r.cpu_s / r.msgs * 1e6:.2f} | {r.wall_s / r.msgs * 1e6:.2f} | {r.rss_gb:.2f} | '
                     f'{r.load:.1f} |')
    return '\n'.join(lines)


def ratios(rows: list[Row]) -> list[str]:
    out = []
    by = {(r.tool, r.tree, r.hours): r for r in rows}
    for tool in TOOLS:
        a, b = by.get((tool, 'this', 1.0)), by.get((tool, 'this', 4.0))
        if a and b:
            out.append(f'{tool}: time per message 4 h / 1 h = {b.cpu_s / b.msgs / (a.cpu_s / a.msgs):.2f} '
                       f'CPU, {b.wall_s / b.msgs / (a.wall_s / a.msgs):.2f} wall (bar ≤ 1.15); '
                       f'4-h max RSS {b.rss_gb:.2f} GB (bar ≤ 1.0)')
        m = by.get((tool, 'ab', 1.0))
        if a and m:
            out.append(f'{tool}: 1 h, this / A-B tree = {a.cpu_s / m.cpu_s:.2f} CPU, '
                       f'{a.wall_s / m.wall_s:.2f} wall (bar ≤ 1)')
    return out


def tree_commit(tree: Path) -> str:
    """The A/B tree's commit (short), as its rows' label in the Results."""
    r = subprocess.run(['git', '-C', str(tree), 'rev-parse', '--short', 'HEAD'], capture_output=True,
                       text=True)
    return r.stdout.strip() or 'unknown commit'


def random_walk_check(work: Path) -> list[str]:
    """Issue 18: the 4-h calibration resolves K, its median within 15 % of the truth."""
    from virtual_gyro.core.calibration import load_calibration

    path = work / 'cal_this_4h.yaml'
    if not path.is_file():
        return []
    cal = load_calibration(path)
    k = np.array([s.gyro.random_walk for s in cal.sensors]) * math.degrees(1.0) * 3600.0 * 60.0
    resolved = np.array([s.gyro.resolved['random_walk'] for s in cal.sensors])
    med = float(np.median(k)) / K_TRUTH_DEG_H_SQRT_H
    return [f'calibration_node 4 h: median K / truth = {med:.3f} (bar within 15 %), '
            f'{int(resolved.sum())}/{resolved.size} sensor axes resolved']


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--dir', type=Path, default=Path('/tmp/vg_long'), help='where the bags are (made once)')
    ap.add_argument('--ab', type=Path, help='another checkout (with install/) to run on the 1-h bag')
    ap.add_argument('--ab-4h', action='store_true', help='run the A/B tree on the 4-h bag too')
    ap.add_argument('--tools', nargs='+', default=list(TOOLS), choices=TOOLS)
    ap.add_argument('--hours', nargs='+', type=float, default=[1.0, 4.0], choices=[1.0, 4.0],
                    help='the bag lengths to run (default both)')
    ap.add_argument('--repeat', type=int, default=1, help='runs per row, interleaved: the best time is kept')
    ap.add_argument('--out', type=Path, help='also write the table here')
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    work = args.dir / 'out'
    work.mkdir(exist_ok=True)
    bags = {h: bag(args.dir, h) for h in args.hours}
    configs = [(tool, tree, label, hours) for tool in TOOLS if tool in args.tools
               for hours in args.hours
               for tree, label in ((ROOT, 'this'), (args.ab, 'ab'))
               if tree is not None and (label == 'this' or hours == 1.0 or args.ab_4h)]
    if args.ab is not None:
        print(f'ab tree: {args.ab} at {tree_commit(args.ab)}', flush=True)
    runs: dict[tuple, list[Run]] = {c: [] for c in configs}
    loads: dict[tuple, list[float]] = {c: [] for c in configs}
    for _ in range(args.repeat):       # interleaved: a change of load hits every configuration
        for c in configs:
            tool, tree, label, hours = c
            loads[c].append(os.getloadavg()[0])
            runs[c].append(child(tree, command(tool, tree, label, hours, bags[hours], work)))
            print(f'{tool} {label} {hours:g} h: {runs[c][-1]} load {loads[c][-1]:.1f}', flush=True)
    rows = [Row(c[0], c[2], c[3], min(r.wall_s for r in runs[c]), min(r.cpu_s for r in runs[c]),
                max(r.rss_gb for r in runs[c]), sum(loads[c]) / len(loads[c])) for c in configs]
    text = table(rows) + '\n\n' + '\n'.join(ratios(rows) + random_walk_check(work)) + '\n'
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
