"""Intervals for the tables: a two-level bootstrap over training seeds and evaluation samples.

A table cell is the mean of a per-sample score (PGA: 1 if the last waypoint arrives; PCF: 1 if
collision-free; J-dagger: the sample's objective) over the evaluation samples of every training
seed of a method.  Both the seeds and the samples are random draws, so both are resampled:
each bootstrap replicate draws S seeds with replacement, and for each drawn seed its N samples
with replacement.  With one seed this is the ordinary bootstrap over samples.

A difference between two methods evaluated on the same samples (the evaluation draws its pairs
from a seed, so every method sees the same ones) is bootstrapped *paired*: the same seed and
sample indices are drawn for both, which removes the between-sample variance they share.  A
difference is called significant when its 95 % interval excludes 0.

Everything is a pure function of its inputs and ``seed``.
"""

from __future__ import annotations

import numpy as np

#: Bootstrap replicates: the 2.5 / 97.5 percentiles of 2,000 replicates move by about 0.002 on
#: a PGA cell of 256 samples between bootstrap seeds, below the 3 decimals the tables print.
REPLICATES = 2000
#: Two-sided interval level.
LEVEL = 0.95


def _as_runs(scores) -> list[np.ndarray]:
    """``scores``: one per-sample array per training seed (or a single array: one seed)."""
    if isinstance(scores, np.ndarray) and scores.ndim == 1:
        return [scores.astype(np.float64)]
    runs = [np.asarray(s, np.float64).reshape(-1) for s in scores]
    if not runs or any(len(r) == 0 for r in runs):
        raise ValueError("expected at least one seed with at least one sample")
    return runs


def _replicates(runs: list[np.ndarray], rng: np.random.Generator, reps: int) -> np.ndarray:
    """(reps,) bootstrap means: seeds drawn with replacement, then samples within each seed."""
    s = len(runs)
    out = np.empty(reps)
    for b in range(reps):
        picks = rng.integers(0, s, s)
        total = count = 0.0
        for k in picks:
            r = runs[k]
            idx = rng.integers(0, len(r), len(r))
            total += r[idx].sum()
            count += len(r)
        out[b] = total / count
    return out


def interval(scores, seed: int = 0, reps: int = REPLICATES, level: float = LEVEL) -> dict:
    """{"mean", "lo", "hi", "seeds", "samples"} of a method's per-sample scores (one array per
    training seed): the pooled mean and its bootstrap ``level`` interval."""
    runs = _as_runs(scores)
    mean = float(np.concatenate(runs).mean())
    reps_ = _replicates(runs, np.random.default_rng(seed), reps)
    a = (1 - level) / 2
    return {"mean": mean, "lo": float(np.quantile(reps_, a)), "hi": float(np.quantile(reps_, 1 - a)),
            "seeds": len(runs), "samples": int(sum(len(r) for r in runs))}


def paired_difference(a, b, seed: int = 0, reps: int = REPLICATES, level: float = LEVEL) -> dict:
    """Mean of a - b and its paired bootstrap interval; ``a`` and ``b`` are per-sample scores of two
    methods on the same samples, one array per training seed (seed k of ``a`` paired with seed k of
    ``b``).  ``significant``: the interval excludes 0."""
    ra, rb = _as_runs(a), _as_runs(b)
    if len(ra) != len(rb) or any(len(x) != len(y) for x, y in zip(ra, rb)):
        raise ValueError("paired scores need the same seeds and samples for both methods")
    d = interval([x - y for x, y in zip(ra, rb)], seed, reps, level)
    return dict(d, significant=bool(d["lo"] > 0 or d["hi"] < 0))


def unpaired_difference(a, b, seed: int = 0, reps: int = REPLICATES, level: float = LEVEL) -> dict:
    """Mean of a - b and its bootstrap interval when the two cannot be paired (different numbers of
    training seeds): each replicate resamples ``a`` and ``b`` independently (two-level, as
    :func:`interval`).  Wider than the paired interval, since shared sample variance stays in."""
    ra, rb = _as_runs(a), _as_runs(b)
    rng = np.random.default_rng(seed)
    d = _replicates(ra, rng, reps) - _replicates(rb, rng, reps)
    q = (1 - level) / 2
    mean = float(np.concatenate(ra).mean() - np.concatenate(rb).mean())
    lo, hi = float(np.quantile(d, q)), float(np.quantile(d, 1 - q))
    return {"mean": mean, "lo": lo, "hi": hi, "seeds": min(len(ra), len(rb)), "significant": bool(lo > 0 or hi < 0)}


def format_cell(iv: dict, digits: int = 3) -> str:
    """``0.461 [0.43, 0.49]``: the mean and its interval, as the tables print it."""
    return f"{iv['mean']:.{digits}f} [{iv['lo']:.2f}, {iv['hi']:.2f}]"
