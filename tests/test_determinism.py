"""Reproducible training: the same config gives bit-identical weights and losses, for any loader
worker count, killed and resumed or not; the trainers leave the caller's torch state as it was."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

from exaug.pipeline.errors import StageError
from exaug.trainer import train as tr
from exaug.trainer.dvmpc import train as dvt
from exaug.trainer.synthetic import write_synthetic_shard

#: metrics.jsonl fields that measure time, not learning.
TIMING = ("steps_per_s", "samples_per_s", "time")


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    d = tmp_path_factory.mktemp("det")
    gs = write_synthetic_shard(d / "gs.zarr", dataset="gs", episodes=3, frames=20, size=(32, 32), rate=3.0,
                               pair_window=12, seed=1)
    kitti = write_synthetic_shard(d / "kitti.zarr", dataset="kitti", episodes=2, frames=20, size=(48, 40),
                                  rate=10.0, pair_window=2, speed=1.0, seed=2, with_truth=False)
    return gs, kitti


def _cfg(stores, out, **kw) -> dict:
    cfg = {"out": str(out), "shards": [{"path": str(stores[0]), "weight": 2.0}, str(stores[1])], "steps": 6,
           "batch_size": 4, "image_size": [32, 32], "model": {"width": 0.25, "hidden": 32}, "workers": 0,
           "log_every": 1, "checkpoint_every": 3}
    cfg.update(kw)
    return cfg


def _weights(run) -> dict:
    return torch.load(run / "model.pt", map_location="cpu", weights_only=False)["model"]


def _equal(a: dict, b: dict) -> bool:
    assert a.keys() == b.keys()
    return all(torch.equal(a[k], b[k]) for k in a)


def _losses(run) -> dict:
    """{step: the logged loss terms}; each step is logged once, a resumed run's too."""
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in lines]
    assert steps == sorted(set(steps)), f"metrics.jsonl repeats or reorders steps: {steps}"
    return {r["step"]: {k: v for k, v in r.items() if k not in TIMING} for r in lines}


def test_the_same_config_trains_to_bit_identical_weights_and_losses(shards, tmp_path):
    a = tr.train(_cfg(shards, tmp_path / "a"), progress=False)
    b = tr.train(_cfg(shards, tmp_path / "b"), progress=False)
    assert _equal(_weights(a), _weights(b))
    assert _losses(a) == _losses(b) and sorted(_losses(a)) == [1, 2, 3, 4, 5, 6]
    # the comparison can fail: another seed learns other weights
    c = tr.train(_cfg(shards, tmp_path / "c", seed=1), progress=False)
    assert not _equal(_weights(a), _weights(c))
    # train.json says what the reproducibility covers
    det = json.loads((a / "train.json").read_text())["determinism"]
    assert det["torch"] == torch.__version__ and det["threads"] == tr.default_threads()
    assert det["deterministic_algorithms"] is True and det["warn_only"] is False


def test_weights_do_not_depend_on_the_loader_worker_count(shards, tmp_path):
    # (Before the thread count was a setting it was cores - workers, and the weights moved by ~3e-7.)
    w0 = tr.train(_cfg(shards, tmp_path / "w0", workers=0), progress=False)
    w1 = tr.train(_cfg(shards, tmp_path / "w1", workers=1), progress=False)
    assert _equal(_weights(w0), _weights(w1))
    assert _losses(w0) == _losses(w1)


def test_a_killed_and_resumed_run_is_bit_identical_to_an_uninterrupted_one(shards, tmp_path, monkeypatch):
    full = tr.train(_cfg(shards, tmp_path / "full"), progress=False)

    class Killed(Exception):
        pass

    calls = []
    real = tr.loss_terms

    def dies_in_step_5(*a, **kw):  # after the step-3 checkpoint, with step 4 done and logged
        calls.append(1)
        if len(calls) == 5:
            raise Killed
        return real(*a, **kw)

    monkeypatch.setattr(tr, "loss_terms", dies_in_step_5)
    with pytest.raises(Killed):
        tr.train(_cfg(shards, tmp_path / "killed"), progress=False)
    assert not torch.are_deterministic_algorithms_enabled()  # restored on the way out too
    monkeypatch.setattr(tr, "loss_terms", real)
    resumed = tr.train(_cfg(shards, tmp_path / "killed"), progress=False)
    assert _equal(_weights(full), _weights(resumed))
    assert _losses(full) == _losses(resumed)


def test_training_leaves_the_callers_torch_state_as_it_was(shards, tmp_path):
    """The evaluate stage and tests train in their own process: threads, the deterministic flag and
    the random generators are theirs again afterwards."""
    threads = torch.get_num_threads()
    torch.set_num_threads(3)
    torch.manual_seed(123)
    np.random.seed(123)
    random.seed(123)
    rng = (torch.get_rng_state(), np.random.get_state()[1].copy(), random.getstate())
    try:
        tr.train(_cfg(shards, tmp_path / "run", steps=2), progress=False)
        assert torch.get_num_threads() == 3
        assert not torch.are_deterministic_algorithms_enabled()
        assert torch.equal(torch.get_rng_state(), rng[0])
        assert (np.random.get_state()[1] == rng[1]).all() and random.getstate() == rng[2]
    finally:
        torch.set_num_threads(threads)


def test_the_thread_count_is_part_of_what_a_run_learned(shards, tmp_path):
    """Results depend on the intra-op thread count: a run does not resume under another one; under
    its own it resumes to the weights of an unbroken run."""
    run = tr.train(_cfg(shards, tmp_path / "run", steps=3, threads=1), progress=False)
    with pytest.raises(StageError, match="different config"):
        tr.train(_cfg(shards, run, steps=6, threads=2), progress=False)
    resumed = tr.train(_cfg(shards, run, steps=6, threads=1), progress=False)
    full = tr.train(_cfg(shards, tmp_path / "full", threads=1), progress=False)
    assert _equal(_weights(full), _weights(resumed))


def test_threads_default_to_every_core_and_auto_is_the_count_itself(shards, tmp_path):
    """``auto`` (the default) is the process's core count, resolved before the learning key: a run
    with the explicit count is the same run (it returns at once), another count is not."""
    n = tr.default_threads()
    a = tr.train(_cfg(shards, tmp_path / "auto", steps=2), progress=False)
    done = json.loads((a / "train.json").read_text())
    assert done["determinism"]["threads"] == n and done["learning_key"]["threads"] == n
    b = tr.train(_cfg(shards, tmp_path / "auto", steps=2, threads=n), progress=False)
    assert (b / "train.json").read_text() == (a / "train.json").read_text()


def test_dvmpc_trains_bit_identically_for_any_worker_count(tmp_path):
    shard = write_synthetic_shard(tmp_path / "gs.zarr", episodes=4, frames=40, size=(32, 16))
    cfg = {"shards": [str(shard)], "steps": {"predictor": 4, "traversability": 2, "policy": 4}, "batch_size": 8,
           "model": {"width": 0.25, "levels": 2, "hidden": 32}, "log_every": 1, "checkpoint_every": 2,
           "fidelity_samples": 1, "picture_samples": 0}
    w0 = dvt.train_dvmpc(dict(cfg, workers=0), run_dir=tmp_path / "w0", progress=False)
    w1 = dvt.train_dvmpc(dict(cfg, workers=1), run_dir=tmp_path / "w1", progress=False)
    s1 = dvt.train_dvmpc(dict(cfg, workers=0, seed=1), run_dir=tmp_path / "s1", progress=False)
    assert _equal(_weights(w0), _weights(w1)) and not _equal(_weights(w0), _weights(s1))
    assert _losses_dvmpc(w0) == _losses_dvmpc(w1)
    det = json.loads((w0 / "train.json").read_text())["determinism"]
    assert det["threads"] == tr.default_threads() and det["deterministic_algorithms"] is True
    assert det["torch"] == torch.__version__


def _losses_dvmpc(run) -> list:
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING}
            for x in (run / "metrics.jsonl").read_text().splitlines()]
