#!/usr/bin/env python3
"""Long recordings: ``calibration_node`` and ``fuse_bag`` on 1 h against 4 h of the same array.

The paper's Table 1 array (config/simulate_table1.yaml: 16 gyros × 100 Hz), simulated once per length
with the installed ``simulate`` (``--dir``, reused when there). Every run is a child process: its wall
time, time per sensor message and max RSS (``os.wait4``'s rusage of that child alone). With ``--ab
TREE`` (a checkout with its own ``install/``, e.g. the main branch) the same runs of that tree's
executables on the 1-h bag follow in the same run, for the "no slower than before" ratio (and with
``--ab-4h`` on the 4-h bag too: 4-5 GB there). The load average is printed next to each row.

    python bench/long_recordings.py [--dir /tmp/vg_long] [--ab /work/main] [--ab-4h] [--repeat N]
                                    [--tools calibration_node fuse_bag] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'simulate_table1.yaml'
SENSORS = 16


class Row(NamedTuple):
    tool: str
    tree: str
    hours: float
    wall_s: float
    us_per_msg: float
    rss_gb: float
    load: float


def exe(tree: Path, name: str) -> str:
    return str(tree / 'install' / 'virtual_gyro' / 'lib' / 'virtual_gyro' / name)


def child(tree: Path, cmd: list[str]) -> tuple[float, float]:
    """Wall time (s) and max RSS (GB) of one child process, in ``tree``'s environment (its
    env.sh: its own install on the Python path; the shell execs the command, one process)."""
    t0 = time.perf_counter()
    shell = ['bash', '-c', f'. "{tree}/env.sh" >/dev/null && exec "$@"', 'bench']
    p = subprocess.Popen(shell + cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _pid, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode(errors='replace') if p.stderr else ''
    if status != 0:
        sys.exit(f'{" ".join(cmd)} failed:\n{err[-2000:]}')
    return wall, ru.ru_maxrss / 1e6


def bag(dirpath: Path, hours: float) -> Path:
    out = dirpath / f'table1_{hours:g}h'
    if not (out / 'metadata.yaml').is_file():
        child(ROOT, [exe(ROOT, 'simulate'), '--config', str(CONFIG), '--duration', str(hours * 3600),
                     '--quiet', str(out)])
    return out


def run(tool: str, tree: Path, label: str, hours: float, path: Path, work: Path, repeat: int) -> Row:
    """The best wall time of ``repeat`` runs (the machine is shared) and the largest max RSS."""
    n_msgs = int(SENSORS * 100 * hours * 3600)
    cal = work / f'cal_this_{hours:g}h.yaml'
    if tool == 'calibration_node':
        cmd = [exe(tree, tool), str(path), '-o', str(work / f'cal_{label}_{hours:g}h.yaml'), '--quiet']
    else:
        if not cal.exists():
            child(ROOT, [exe(ROOT, 'calibration_node'), str(path), '-o', str(cal), '--quiet'])
        cmd = [exe(tree, tool), str(path), str(work / f'fused_{label}_{hours:g}h'), '--calibration', str(cal),
               '--no-progress']
    load = os.getloadavg()[0]
    runs = [child(tree, cmd) for _ in range(repeat)]
    wall = min(w for w, _ in runs)
    return Row(tool, label, hours, wall, wall / n_msgs * 1e6, max(r for _, r in runs), load)


def table(rows: list[Row]) -> str:
    lines = ['| tool | tree | bag | wall s | µs / message | max RSS GB | load (1 min) |',
             '|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(f'| {r.tool} | {r.tree} | {r.hours:g} h | {r.wall_s:.1f} | {r.us_per_msg:.2f} | '
                     f'{r.rss_gb:.2f} | {r.load:.1f} |')
    return '\n'.join(lines)


def ratios(rows: list[Row]) -> list[str]:
    out = []
    by = {(r.tool, r.tree, r.hours): r for r in rows}
    for tool in ('calibration_node', 'fuse_bag'):
        a, b = by.get((tool, 'this', 1.0)), by.get((tool, 'this', 4.0))
        if a and b:
            out.append(f'{tool}: time per message 4 h / 1 h = {b.us_per_msg / a.us_per_msg:.2f} '
                       f'(bar ≤ 1.15); 4-h max RSS {b.rss_gb:.2f} GB (bar ≤ 1.0)')
        m = by.get((tool, 'ab', 1.0))
        if a and m:
            out.append(f'{tool}: 1 h, this / A-B tree = {a.wall_s / m.wall_s:.2f} (bar ≤ 1)')
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--dir', type=Path, default=Path('/tmp/vg_long'), help='where the bags are (made once)')
    ap.add_argument('--ab', type=Path, help='another checkout (with install/) to run on the 1-h bag')
    ap.add_argument('--ab-4h', action='store_true', help='run the A/B tree on the 4-h bag too')
    ap.add_argument('--tools', nargs='+', default=['calibration_node', 'fuse_bag'])
    ap.add_argument('--repeat', type=int, default=1, help='runs per row: the best time is kept')
    ap.add_argument('--out', type=Path, help='also write the table here')
    args = ap.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    work = args.dir / 'out'
    work.mkdir(exist_ok=True)
    bags = {h: bag(args.dir, h) for h in (1.0, 4.0)}
    rows = []
    for tool in ('calibration_node', 'fuse_bag'):
        if tool not in args.tools:
            continue
        for hours in (1.0, 4.0):
            rows.append(run(tool, ROOT, 'this', hours, bags[hours], work, args.repeat))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
            if args.ab and (hours == 1.0 or args.ab_4h):
                rows.append(run(tool, args.ab, 'ab', hours, bags[hours], work, args.repeat))
                print(table(rows[-1:]).splitlines()[-1], flush=True)
    text = table(rows) + '\n\n' + '\n'.join(ratios(rows)) + '\n'
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
