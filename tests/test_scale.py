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
    default, and 16 frames: two 8-frame render shards) and some, with a head or a tail of rows left
    (12: [0, 12) is shard 0 and 4 rows, [12, 20) 4 rows and the last shard of 4).  Partitions that
    cover none: test_any_partition_size_gives_the_same_bytes (3 and 7 frames)."""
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
    # (and, whatever the partitions, the clouds' assembly pieces their point shards)
    expect = {None: {"data/depth", "data/image", "data/valid"}, 16: {"data/image", "data/valid"},
              12: {"data/image", "data/valid"}}
    for size, arrays in expect.items():
        encoded.clear()
        got = run(tmp_path / f"p{size}", size)
        assert got == want, size
        assert set().union(*encoded.values()) == arrays | {"clouds/points", "clouds/weights"}, (size, encoded)


def test_ingest_encodes_its_shards_in_assembly_pieces_to_the_drivers_bytes(tmp_path, monkeypatch):
    """Ingest's shards are encoded after its partitions, one assembly piece per zarr shard (where a
    source's frames land is known only then), and finalize links them: the episode store is the bytes
    of a finalize that encodes every shard itself, with shards of 3 frames that cross the two
    sources' boundary (frames 9-11), rgb and true depth; a piece left by a killed run is reused."""
    import shutil

    import tiny_chain

    from exaug.pipeline import runner
    from exaug.pipeline.runner import run_stage
    from exaug.stages.ingest import IngestStage

    monkeypatch.setattr(IngestStage, "shard_frames", 3)

    def ingest(root):
        synth, ing = tiny_chain.chain(root)[:2]
        if not (root / "raw").exists():
            run_stage(synth, progress=False)
        return ing

    ing = ingest(tmp_path / "pieces")
    out = run_stage(ing, progress=False)
    rep = out.report
    assert rep["timings"]["assembly_pieces"] == 7 and rep["partitions"] == 2  # 20 frames, 2 sources
    assert rep["counts"]["frames_out"] == 20 and (ing.out / "data" / "depth_true").is_dir()
    shutil.copytree(tmp_path / "pieces" / "raw", tmp_path / "driver" / "raw")
    with monkeypatch.context() as m:
        m.setattr(IngestStage, "assembly", lambda self, results, parts, folder: [])
        drv = ingest(tmp_path / "driver")
        run_stage(drv, progress=False)
    assert _digest(drv.out) == _digest(ing.out)

    # killed after 3 pieces: the rerun encodes the other 4 and gives the same bytes
    shutil.copytree(tmp_path / "pieces" / "raw", tmp_path / "killed" / "raw")
    calls = []
    real = runner._run_assembly

    def dies(stage, key):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(key)
        return real(stage, key)

    killed = ingest(tmp_path / "killed")
    with monkeypatch.context() as m:
        m.setattr(runner, "_run_assembly", dies)
        with pytest.raises(KeyboardInterrupt):
            run_stage(killed, progress=False)
    again = run_stage(ingest(tmp_path / "killed"), progress=False)
    assert again.report["timings"]["assembly_pieces"] == 7
    assert _digest(again.stage.out) == _digest(ing.out)


def test_clouds_encode_their_point_shards_in_assembly_pieces_to_the_drivers_bytes(tmp_path, monkeypatch):
    """The ragged cloud arrays' shards (of points, not frames) are encoded after the clouds
    partitions in assembly pieces and linked by finalize; the shards copy the clouds store's files.
    With shards of 512 points in chunks of 64 (many pieces, crossing the partitions' points), the
    clouds and shard stores are the bytes of a finalize that encodes every shard itself."""
    import shutil

    import tiny_chain

    from exaug.pipeline import stores
    from exaug.pipeline.runner import run_stage
    from exaug.stages import clouds as clouds_mod

    for mod in (stores, clouds_mod):
        monkeypatch.setattr(mod, "CLOUD_SHARD_POINTS", 512)
        monkeypatch.setattr(mod, "CLOUD_CHUNK_POINTS", 64)

    def run(root):
        stages = tiny_chain.chain(root)
        for st in stages:
            run_stage(st, progress=False)
        return stages

    got = run(tmp_path / "pieces")
    rep = got[3].report()
    assert rep["timings"]["assembly_pieces"] > 2 and rep["partitions"] == 3, rep["timings"]
    for sub in ("raw", "episodes", "depth"):
        shutil.copytree(tmp_path / "pieces" / sub, tmp_path / "driver" / sub)
    with monkeypatch.context() as m:
        m.setattr(clouds_mod.CloudStage, "assembly", lambda self, results, parts, folder: [])
        want = run(tmp_path / "driver")
    assert "assembly_pieces" not in want[3].report()["timings"]
    for a, b in zip(got[3:], want[3:]):
        assert _digest(a.out) == _digest(b.out), a.name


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
# a real multi-node Ray cluster: separate `ray start` nodes joined by address, one node lost

_STAGES = [a for k in ("synth", "ingest", "depth", "clouds", "render") for a in ("--only", k)]
_STORES = ("depth/recon/gt.zarr", "clouds/recon/gt.zarr", "shards/realsense_d435i/recon.zarr")


def _exaug_run(args, timeout=400, chaos=None):
    """`exaug run ARGS` in a process of its own (the driver); ``chaos``: (stage, seconds, markers)
    for tests/ray_chaos.py's slow partitions.  Returns the process."""
    import subprocess
    import sys
    from pathlib import Path

    exe = [str(Path(sys.executable).with_name("exaug"))]
    if chaos is not None:
        exe = [sys.executable, str(Path(__file__).with_name("ray_chaos.py")), *map(str, chaos)]
    return subprocess.Popen([*exe, "run", *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _finish(proc, timeout=400):
    import subprocess

    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        raise AssertionError(f"exaug run did not finish in {timeout} s:\n{out[-4000:]}") from None
    return proc.returncode, out


def test_a_two_node_ray_cluster_gives_the_process_pools_bytes_and_survives_a_lost_node(tmp_path):
    """Two `ray start` nodes of one CPU each, joined by address (LocalCluster: the head at this
    machine's address, the second node at 127.0.0.2), and `exaug run --executor ray --address 127.0.0.1:PORT` on the tiny run manifest in
    partitions of 4 frames: the tasks spread over both nodes, and the depth, clouds and shard stores
    are the process pool's bytes.  Then, in a second run, the second node's raylet is SIGKILLed
    while one of its render partitions is in flight: Ray retries the lost task on the head (a worker
    lost with its node is a system failure, retried up to max_retries; the stage object and the
    partitions' small results are held by the driver, on the head), so the run completes there,
    with every partition and frame, and the same bytes."""
    ray = pytest.importorskip("ray")  # noqa: F841
    import json
    import shutil
    import sys
    import time

    from test_pipeline import write_run

    from exaug.pipeline.ray_cluster import LocalCluster
    from exaug.pipeline.runner import read_report

    if not sys.platform.startswith("linux"):
        pytest.skip("LocalCluster finds a node's processes in /proc")
    # the reference: synth + ingest + the frame-range stages on the process pool
    ref = write_run(tmp_path / "process")
    rc, out = _finish(_exaug_run([ref, "--workers", "2", "--partition-frames", "4", *_STAGES]))
    assert rc == 0, out[-4000:]
    want = {rel: _digest(tmp_path / "process" / "out" / rel) for rel in _STORES}

    def fresh(name):  # the same raw data and episode store (cache hits): the cluster runs the rest
        run = write_run(tmp_path / name)
        shutil.copytree(tmp_path / "process" / "raw", tmp_path / name / "raw")
        shutil.copytree(tmp_path / "process" / "out" / "episodes", tmp_path / name / "out" / "episodes")
        return run

    with LocalCluster(nodes=2, cpus=1) as cluster:
        assert cluster.address.startswith("127.0.0.1:")
        run = fresh("ray")
        args = [run, "--executor", "ray", "--address", cluster.address, "--partition-frames", "4", *_STAGES]
        rc, out = _finish(_exaug_run(args))
        assert rc == 0, out[-4000:]
        got = {rel: _digest(tmp_path / "ray" / "out" / rel) for rel in _STORES}
        assert got == want
        nodes, tasks = {}, 0
        for rel in _STORES:
            rep = read_report(tmp_path / "ray" / "out" / rel)
            tasks += rep["partitions"] + rep["timings"].get("assembly_pieces", 0)  # clouds: its point shards
            for ip, n in rep["nodes"].items():
                nodes[ip] = nodes.get(ip, 0) + n
        # the head at this machine's address (Ray's choice for a head), the second node at 127.0.0.2
        assert len(nodes) == 2 and "127.0.0.2" in nodes and sum(nodes.values()) == tasks >= 15, nodes

        # a node lost mid-stage: render's partitions sleep 4 s each; kill node 2's raylet while it
        # runs one of them
        run = fresh("lost")
        markers = tmp_path / "markers"
        markers.mkdir()
        args = [run, "--executor", "ray", "--address", cluster.address, "--partition-frames", "4", *_STAGES]
        proc = _exaug_run(args, chaos=("render", 4, markers))
        try:
            t0 = time.monotonic()
            while not any(m.name.split("@")[1] == "127.0.0.2" for m in markers.iterdir()):
                assert proc.poll() is None, proc.communicate()[0][-4000:]
                assert time.monotonic() - t0 < 300, "no render partition ran on the second node"
                time.sleep(0.1)
            lost = {m.name.split("@")[0] for m in markers.iterdir() if m.name.split("@")[1] == "127.0.0.2"}
            cluster.kill_raylet(1)
            rc, out = _finish(proc)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert rc == 0, out[-4000:]  # it completed, on the head
    seen = [m.name.split("@")[:2] for m in markers.iterdir()]
    for key in lost:  # the partition in flight on the lost node ran again on the head
        assert any(k == key and ip != "127.0.0.2" for k, ip in seen), (key, seen)
    rep = read_report(tmp_path / "lost" / "out" / _STORES[2])
    assert rep["partitions"] == 5 and rep["counts"]["frames_out"] == 20 and not rep["skipped"]
    head = [ip for ip in rep["nodes"] if ip != "127.0.0.2"]
    assert head and sum(rep["nodes"].values()) <= 5, json.dumps(rep["nodes"])
    assert {rel: _digest(tmp_path / "lost" / "out" / rel) for rel in _STORES} == want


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

    from exaug.trainer.loading import load_policy
    from exaug.trainer.synthetic import write_synthetic_shard
    from exaug.trainer.train import train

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
    # recon was measured: the corpus costs recon's own work per frame, every stage and camera
    rec = [r for r in d["runs"]["2"] if r["label"].split(":")[1].split("/")[-1] == "recon"]
    assert ex["basis"] == {"recon": "measured"} and d["datasets"]["recon"]["frames"] == rows["ingest"]["frames"]
    work_s = sum(r["partitions_s"] / r["frames"] for r in rec) * 1e6
    fin_s = sum(r["finalize_s"] / r["frames"] for r in rec) * 1e6
    for m in (1, 4):
        assert ex["hours"][str(m)]["total_h"] * 3600 == pytest.approx(work_s / (m * cores) + fin_s)
    # a dataset that was not measured costs the measured frames' mean
    other = extrapolate(d["summary"], {"kitti": 10}, [1], cores, d["datasets"])
    assert other["basis"] == {"kitti": "pooled"}
    assert other["bytes"] == pytest.approx(sum(x["kib_per_frame"] for x in d["summary"]) * 1024 * 10)
    assert other["hours"][1]["partitions_h"] * 3600 == pytest.approx(
        sum(x["work_ms_per_frame"] for x in d["summary"]) / 1000 * 10 / cores)
    md = (out / "scale.md").read_text()
    assert "| render (realsense_d435i) |" in md and "| recon |" in md
