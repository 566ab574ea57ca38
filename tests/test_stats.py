"""The tables' intervals: a two-level bootstrap over training seeds and evaluation samples."""

import numpy as np
import pytest

from exaug.trainer.stats import format_cell, interval, paired_difference, unpaired_difference


def test_a_constant_score_has_a_zero_width_interval():
    iv = interval([np.ones(50), np.ones(70)])
    assert iv == {"mean": 1.0, "lo": 1.0, "hi": 1.0, "seeds": 2, "samples": 120}


def test_one_seed_is_the_ordinary_bootstrap_of_a_proportion():
    rng = np.random.default_rng(3)
    x = (rng.random(256) < 0.5).astype(float)
    iv = interval(x, seed=1)
    half = (iv["hi"] - iv["lo"]) / 2
    se = np.sqrt(x.mean() * (1 - x.mean()) / len(x))
    assert iv["lo"] < x.mean() < iv["hi"]
    assert half == pytest.approx(1.96 * se, rel=0.15)  # the normal approximation's half width


def test_seeds_that_disagree_widen_the_interval_beyond_the_samples_noise():
    # Two training seeds, each perfectly consistent on its samples but far apart: the samples
    # alone would give a zero-width interval; resampling the seeds gives (nearly) the whole span.
    iv = interval([np.full(256, 0.2), np.full(256, 0.8)], seed=0)
    assert iv["mean"] == pytest.approx(0.5)
    assert iv["lo"] == pytest.approx(0.2) and iv["hi"] == pytest.approx(0.8)


def test_paired_differences_remove_the_variance_both_methods_share():
    rng = np.random.default_rng(0)
    base = rng.normal(0, 1, (3, 256))  # hard and easy samples, shared by both methods
    a, b = base + 0.1, base
    d = paired_difference(list(a), list(b), seed=2)
    assert d["mean"] == pytest.approx(0.1) and d["lo"] == pytest.approx(0.1) and d["significant"]
    unpaired_half = (interval(list(a))["hi"] - interval(list(a))["lo"]) / 2
    assert unpaired_half > 0.05  # the same 0.1 gap would not show unpaired
    same = paired_difference(list(base), list(base.copy()))
    assert not same["significant"] and same["mean"] == 0.0


def test_paired_scores_must_share_seeds_and_samples():
    with pytest.raises(ValueError):
        paired_difference([np.ones(3)], [np.ones(4)])
    with pytest.raises(ValueError):
        paired_difference([np.ones(3), np.ones(3)], [np.ones(3)])


def test_intervals_are_a_function_of_the_seed():
    x = [np.random.default_rng(1).random(100) for _ in range(3)]
    assert interval(x, seed=5) == interval(x, seed=5)
    assert format_cell({"mean": 0.4613, "lo": 0.4321, "hi": 0.4911}) == "0.461 [0.43, 0.49]"


def test_an_unpaired_difference_keeps_the_shared_sample_variance_the_paired_one_removes():
    rng = np.random.default_rng(3)
    base = rng.random(200)  # per-sample difficulty both methods share
    a, b = [base + 0.05 + 0.01 * rng.standard_normal(200)], [base + 0.01 * rng.standard_normal(200)]
    p, u = paired_difference(a, b), unpaired_difference(a, b)
    assert p["mean"] == pytest.approx(u["mean"]) == pytest.approx(float(np.mean(a[0] - b[0])))
    assert p["significant"] and not u["significant"]  # 0.05 apart, per-sample spread 0.29
    assert u["hi"] - u["lo"] > 5 * (p["hi"] - p["lo"])
