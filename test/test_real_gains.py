"""MIMU4444 exp1 in motion: the engine with the relative gains and their residual in the noise (issue 16).

The gains, the mountings and κ (``gain_residual``) fitted on the first half of the motion, the noise terms
and biases from calibration_node on the still windows; IMUs 1-4 fused against IMUs 5-8 (the engine, default
parameters), the split-array variance gain on the second half of the motion (bench/real_gains.py). Measured:
the plain mean 2.59 before the gains; ours with the gains but without the κ term 3.03, with it 4.58. The
bars are the issue's (≥ 3 and ≥ 1.2× the plain mean's before) and the term's gain, ≥ 1.2× without it:
on 48 s of motion (~3000 samples, correlated over ~0.1 s) a variance ratio has a relative standard
error of ~5 %, so 4.58 against 3.6 (= 1.2 × 3.03) is ~4 σ away. Without the fix (R without the term)
the two runs are the same and the last bar fails. Skipped when the data is absent; the data directory
may be given as VIRTUAL_GYRO_REALDATA.
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))

import real_gains as RG  # noqa: E402
import results as R  # noqa: E402

EXP1 = Path(os.environ.get('VIRTUAL_GYRO_REALDATA', R.REALDATA)) / 'mimu4444_exp1'


@pytest.mark.skipif(not EXP1.is_dir(), reason='real MIMU4444 data absent')
def test_ours_in_motion_with_the_gain_residual() -> None:
    rec = RG.load(EXP1)
    idx = np.flatnonzero(rec.motion)
    cut = int(idx[len(idx) // 2])
    first, second = rec.motion.copy(), rec.motion.copy()
    first[cut:], second[:cut] = False, False
    cal = RG.calibrate(rec, cut, first, 'exp1, motion 1st half')
    before = RG.body_rates(rec.gyro, cal, False)
    body = RG.body_rates(rec.gyro, cal, True)
    split = before[:4].mean(axis=0) - before[4:].mean(axis=0)
    plain, _ = RG.split_variance_gain(before, split, second, False)
    with_term = cal.calibration(True)
    without = replace(with_term, sensors=[replace(s, gain_residual=None) for s in with_term.sensors])
    ours = {name: RG.split_variance_gain(body, RG.ours_split(rec, c), second, False)[0]
            for name, c in (('with', with_term), ('without', without))}
    got = {k: round(float(v.mean()), 2) for k, v in ours.items()}
    assert ours['with'].mean() >= max(3.0, 1.2 * plain.mean()), (got, round(float(plain.mean()), 2))
    assert ours['with'].min() >= 2.0, ours['with'].round(2)
    assert ours['with'].mean() >= 1.2 * ours['without'].mean(), got
