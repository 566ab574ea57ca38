"""Scale-out: partitions of any size, the Ray executor and distributed training give the bytes /
losses of the plain single-process path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

# ----------------------------------------------------------------------------
# partitions of any size, the Ray executor


def _digest(path):
    import hashlib
    import os
    from pathlib import Path

    out = {}
    for r, _d, files in os.walk(path):
        for f in files:
            if f not in ("_stage.json",) and not f.endswith(".lock"):
                p = Path(r) / f
                out[p.relative_to(path).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_any_partition_size_gives_the_same_bytes(tmp_path):
    """depth, clouds and render split by frame ranges of --partition-frames frames (ranges that
    cross episode ends and zarr shards); every file of their stores equals the default split's."""
    import shutil

    import tiny_chain

    from exaug.pipeline.runner import run_stage

    runs = {}
    for size in (None, 3, 7):
        root = tmp_path / f"p{size}"
        if size is not None:  # synth and ingest are not under test: reuse their outputs (cache hits)
            for sub in ("raw", "episodes"):
                shutil.copytree(tmp_path / "pNone" / sub, root / sub)
        stages = tiny_chain.chain(root)
        for st in stages:
            st.partition_frames = size
            run_stage(st, progress=False)
        parts = {st.name: st.report()["partitions"] for st in stages[2:]}
        runs[size] = ({st.name: _digest(st.out) for st in stages[2:]}, parts)
    assert runs[3][1] == {"depth": 7, "clouds": 7, "render": 7}  # 20 frames in 2 episodes
    for size in (3, 7):
        assert runs[size][0] == runs[None][0], size


def test_partitions_encode_their_own_shards_to_the_drivers_bytes(tmp_path, monkeypatch):
    """Depth and render partitions encode the zarr shards wholly inside their frames (PartShards) and
    finalize links them into place: the stores are the bytes of a finalize that encodes every shard
    itself (PartShards.encode patched to encode nothing), for partitions that cover whole shards (the
    default, and 16 frames: two 8-frame render shards), none (3) and some, with a head or a tail of
    rows left (12: [0, 12) is shard 0 and 4 rows, [12, 20) 4 rows and the last shard of 4)."""
    import shutil

    import tiny_chain

    from exaug.pipeline import stores
    from exaug.pipeline.runner import run_stage

    def run(root, size):
        if root.name != "driver":
            for sub in ("raw", "episodes"):
                shutil.copytree(tmp_path / "driver" / sub, root / sub)
        stages = tiny_chain.chain(root)
        for st in stages:
            st.partition_frames = size
            run_stage(st, progress=False)
        return {st.name: _digest(st.out) for st in stages[2:]}

    with monkeypatch.context() as m:
        m.setattr(stores.PartShards, "encode", lambda self, name, rows, dtype=None, **kw: np.asarray(rows, dtype))
        want = run(tmp_path / "driver", None)
    encoded = {}
    orig = stores.PartShards.close

    def close(self):
        encoded.setdefault(self.folder.parent.parent.name, set()).update(self.info)
        orig(self)

    monkeypatch.setattr(stores.PartShards, "close", close)
    # what the partitions encoded: depth is one shard of the 20 frames, render's images shards of 8
    expect = {None: {"data/depth", "data/image", "data/valid"}, 16: {"data/image", "data/valid"}, 3: set(),
              12: {"data/image", "data/valid"}}
    for size, arrays in expect.items():
        encoded.clear()
        got = run(tmp_path / f"p{size}", size)
        assert got == want, size
        assert set().union(*encoded.values()) == arrays, (size, encoded)


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray")
    from exaug.pipeline.executors import configure

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    configure()  # the CLI's executor choice is per process: leave the default for later tests


def test_ray_runs_a_run_manifest_to_the_process_pool_bytes(local_ray, tmp_path):
    from click.testing import CliRunner
    from test_pipeline import write_run

    from exaug.cli import main

    only = [a for k in ("synth", "ingest", "depth", "clouds", "render") for a in ("--only", k)]
    out = {}
    for kind in ("process", "ray"):
        run = write_run(tmp_path / kind)
        res = CliRunner().invoke(main, ["run", str(run), "--workers", "2", "--executor", kind, *only])
        assert res.exit_code == 0, res.output
        out[kind] = {rel: _digest(tmp_path / kind / "out" / rel)
                     for rel in ("episodes/recon.zarr", "depth/recon/gt.zarr", "shards/realsense_d435i/recon.zarr")}
        assert all(out[kind].values())
    assert out["ray"] == out["process"]


def test_ray_retries_a_partition_whose_worker_was_killed(local_ray, tmp_path):
    """A worker SIGKILLed in the middle of a partition: Ray runs the task again and the store is
    the serial run's, byte for byte."""
    import os
    import signal

    import ray.cloudpickle
    import toy_stage

    from exaug.pipeline.executors import RayExecutor
    from exaug.pipeline.runner import run_stage

    class KilledOnce(toy_stage.ToyStage):
        def process(self, key, work):
            marker = self.out.parent / f"killed-{key}"
            if key == "part-002" and not marker.exists():
                marker.touch()
                os.kill(os.getpid(), signal.SIGKILL)
            return super().process(key, work)

    ray.cloudpickle.register_pickle_by_value(toy_stage)  # the workers do not import the tests
    try:
        killed = run_stage(KilledOnce(tmp_path / "ray" / "toy.zarr"), RayExecutor(2), progress=False)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(toy_stage)
    assert (tmp_path / "ray" / "killed-part-002").exists()  # the first attempt did die
    serial = run_stage(toy_stage.ToyStage(tmp_path / "serial" / "toy.zarr"), progress=False)
    assert killed.status == serial.status == "ran"
    assert _digest(killed.stage.out) == _digest(serial.stage.out)


# ----------------------------------------------------------------------------
# distributed training


def test_torchrun_two_processes_train_like_one_at_the_same_global_batch(tmp_path):
    """`torchrun --nproc_per_node 2 -m exaug train` (DDP, gloo on the CPU): each rank takes half
    of every global batch of the seeded stream, BatchNorm sees the global batch, metrics and
    checkpoints come from rank 0 alone.  The logged loss of every step matches one process at the
    same global batch to 1e-4 relative (float sums in another order), the weights to 1e-4."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    import yaml

    from exaug.trainer.synthetic import write_synthetic_shard
    from exaug.trainer.train import load_policy, train

    shard = write_synthetic_shard(tmp_path / "gs.zarr", dataset="gs", episodes=3, frames=20, size=(32, 32),
                                  rate=3.0, pair_window=12, seed=1)
    cfg = {"shards": [str(shard)], "steps": 4, "batch_size": 8, "image_size": [32, 32],
           "model": {"width": 0.25, "hidden": 32}, "workers": 0, "log_every": 1, "checkpoint_every": 2}
    one = train(dict(cfg, out=str(tmp_path / "one")), progress=False)
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(dict(cfg, out=str(tmp_path / "two"))))
    torchrun = Path(sys.executable).with_name("torchrun")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run([str(torchrun), "--standalone", "--nproc_per_node", "2", "-m", "exaug", "train",
                          str(tmp_path / "cfg.yaml")], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    two = tmp_path / "two"
    a = [json.loads(x) for x in (one / "metrics.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (two / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in b] == [1, 2, 3, 4]  # one writer: rank 0
    for ra, rb in zip(a, b):
        assert rb["loss"] == pytest.approx(ra["loss"], rel=1e-4), (ra["step"], ra["loss"], rb["loss"])
    assert json.loads((two / "train.json").read_text())["processes"] == 2
    assert sorted(p.name for p in (two / "checkpoints").iterdir()) == ["latest.pt", "step_0000002.pt",
                                                                      "step_0000004.pt"]
    ma, _ = load_policy(one)
    mb, _ = load_policy(two)  # the DDP run's weights load into the plain policy
    for (k, x), y in zip(ma.state_dict().items(), mb.state_dict().values()):
        assert torch.allclose(x.float(), y.float(), atol=1e-4, rtol=1e-4), k


# ----------------------------------------------------------------------------
# the scale table (exaug scale)


def test_scale_measures_each_data_stage_per_worker_count_and_extrapolates(tmp_path):
    """exaug scale runs the data stages once per worker count into its own folder (not the
    manifest's out) and its table adds up: work and bytes per frame from the stages' reports, wall
    per frame per worker count, and hours = work * frames / cores + serial finalize."""
    import json

    from click.testing import CliRunner
    from test_pipeline import write_run

    from exaug.cli import main
    from exaug.pipeline.runner import read_report
    from exaug.scale import extrapolate

    run = write_run(tmp_path)
    out = tmp_path / "scale"
    res = CliRunner().invoke(main, ["scale", str(run), "--out", str(out), "--workers", "1", "--workers", "2",
                                    "--partition-frames", "5", "--frames", "recon=1000000", "--machines", "1",
                                    "--machines", "4"])
    assert res.exit_code == 0, res.output
    assert not (tmp_path / "out").exists()  # the manifest's own out is left alone
    d = json.loads((out / "scale.json").read_text())
    rows = {r["stage"]: r for r in d["summary"]}
    assert list(rows) == ["ingest", "depth", "clouds", "render (realsense_d435i)"]
    rep = read_report(out / "workers-2" / "shards" / "realsense_d435i" / "recon.zarr")
    r = rows["render (realsense_d435i)"]
    assert r["frames"] == rep["counts"]["frames_out"] > 0 and r["partitions"] == rep["partitions"] > 1
    assert r["work_ms_per_frame"] == 1000 * rep["timings"]["partitions_s"] / r["frames"]
    assert r["kib_per_frame"] == rep["file_manifest"]["bytes"] / 1024 / r["frames"]
    assert set(r["wall_ms_per_frame"]) == {"1", "2"} and r["efficiency"] > 0
    ex = d["extrapolation"]
    cores = ex["cores_per_machine"]
    work_s = sum(x["work_ms_per_frame"] for x in d["summary"]) / 1000 * 1e6
    fin_s = sum(x["finalize_ms_per_frame"] for x in d["summary"]) / 1000 * 1e6
    for m in (1, 4):
        assert ex["hours"][str(m)]["total_h"] * 3600 == pytest.approx(work_s / (m * cores) + fin_s)
    assert extrapolate(d["summary"], 10, [1], cores)["bytes"] == pytest.approx(
        sum(x["kib_per_frame"] for x in d["summary"]) * 1024 * 10)
    assert "| render (realsense_d435i) |" in (out / "scale.md").read_text()
