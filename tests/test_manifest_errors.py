"""No tracebacks on bad input: unsafe names, binary / non-UTF-8 / duplicate-key YAML, ``1e9``,
a full disk and a damaged chunk each give one clear line and the documented exit code."""

from __future__ import annotations

import errno
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fixtures_formats import write_recon

from exaug.cli import main
from exaug.pipeline.errors import StoreError
from exaug.pipeline.manifests import ManifestError, load_camera, load_dataset, load_robot
from exaug.pipeline.stores import EpisodeStore

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = REPO / "manifests"
N = 8
CAMERA = {"model": "kannala_brandt", "width": 80, "height": 60, "fx": 32.0, "fy": 32.0, "cx": 40.0, "cy": 30.0}
ROBOT = {"radius": 0.25, "v_max": 1.0, "w_max": 1.5}


def _one_line_error(r, code: int) -> str:
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, r.output
    return lines[0]


# ----------------------------------------------------------------------------
# Names build output paths


@pytest.mark.parametrize("name", ["../escape", "a/b", "..", ".hidden", "two words", "x;rm"])
def test_an_unsafe_dataset_name_is_a_manifest_error_and_nothing_is_written(name, tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "ds.yaml").write_text(yaml.safe_dump({
        "name": name, "format": "recon", "source": "../raw/recon", "rate": 4.0,
        "robot": str(MANIFESTS / "robots" / "jackal.yaml"), "camera": str(MANIFESTS / "cameras" / "recon_elp_640.yaml"),
        "synth": {"seed": 3, "episodes": 1, "frames": 6}}))
    run = tmp_path / "m" / "run.yaml"
    run.write_text(yaml.safe_dump({"out": "../out/run", "datasets": ["ds.yaml"]}))
    r = CliRunner().invoke(main, ["run", str(run)])
    line = _one_line_error(r, 2)
    assert "ds.yaml" in line and "'name'" in line and repr(name) in line
    assert not (tmp_path / "out").exists() and not (tmp_path / "escape").exists()


@pytest.mark.parametrize("name", ["../../cam", "cams/x", ".."])
def test_an_unsafe_camera_name_is_a_manifest_error(name, tmp_path):
    p = tmp_path / "cam.yaml"
    p.write_text(yaml.safe_dump(dict(CAMERA, name=name)))
    with pytest.raises(ManifestError) as ei:
        load_camera(p)
    assert ei.value.key == "name" and str(p) in str(ei.value)


@pytest.mark.parametrize("edit,key", [({"fx": 1e-300}, "fx"), ({"fy": 1e9}, "fy"), ({"cx": 1e308}, "cx"),
                                      ({"cy": -1e6}, "cy"), ({"width": 200000}, "width"),
                                      ({"width": 16000, "height": 16000}, "width")])
def test_a_camera_no_real_lens_has_is_a_manifest_error_naming_the_key(edit, key, tmp_path):
    """fx = 1e-300 or cx = 1e308 would render all-black shards with exit 0; a 200000^2 camera would
    end in an allocation traceback."""
    p = tmp_path / "cam.yaml"
    p.write_text(yaml.safe_dump(dict(CAMERA, **edit)))
    with pytest.raises(ManifestError) as ei:
        load_camera(p)
    assert ei.value.key == key and str(p) in str(ei.value)


def test_safe_names_and_every_shipped_manifest_still_load():
    for p in sorted((MANIFESTS / "cameras").glob("*.yaml")):
        load_camera(p)
    for p in sorted((MANIFESTS / "datasets").glob("*.yaml")):
        load_dataset(p)


# ----------------------------------------------------------------------------
# YAML that PyYAML would read wrongly or not at all


def _ingest_args(tmp_path: Path, src: Path, robot_file: Path, out: Path | None = None) -> list[str]:
    cam_file = tmp_path / "cam.yaml"
    cam_file.write_text(yaml.safe_dump(CAMERA))
    return ["ingest", "--format", "recon", "--src", str(src), "--out", str(out or tmp_path / "r.zarr"),
            "--camera", str(cam_file), "--robot", str(robot_file), "--rate", "4", "--min-episode-frames", "2"]


BAD_YAML = {
    "binary": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(range(256)), "UTF-8"),
    "latin-1": ("radius: 0.25\nv_max: 1.0\nw_max: 1.5\ndescription: Caf\xe9 robot\n".encode("latin-1"), "UTF-8"),
    "nul": (b"radius: 0.25\nv_max: \x00\x01\n", "not allowed in YAML"),
    "duplicate-key": (b"radius: 0.25\nv_max: 1.0\nw_max: 1.5\nv_max: 2.0\n", "line 2 and again at line 4"),
    "exponent-without-dot": (b"radius: 0.25\nv_max: 1e9\nw_max: 1.5\n", "YAML reads 1e9 as a string"),
}


@pytest.mark.parametrize("case", list(BAD_YAML))
def test_bad_yaml_is_one_line_exit_2(case, tmp_path):
    data, says = BAD_YAML[case]
    robot = tmp_path / "robot.yaml"
    robot.write_bytes(data)
    src = tmp_path / "src"
    write_recon(src, frames=N)
    r = CliRunner().invoke(main, _ingest_args(tmp_path, src, robot))
    line = _one_line_error(r, 2)
    assert str(robot) in line and says in line
    with pytest.raises(ManifestError):
        load_robot(robot)


def test_a_duplicate_key_names_the_key(tmp_path):
    p = tmp_path / "robot.yaml"
    p.write_text("radius: 0.25\nv_max: 1.0\nw_max: 1.5\nradius: 0.3\n")
    with pytest.raises(ManifestError) as ei:
        load_robot(p)
    assert ei.value.key == "radius"


def test_merge_keys_may_still_be_overridden(tmp_path):
    """'<<: *base' then a key of its own is YAML's override idiom, not a duplicate."""
    p = tmp_path / "robot.yaml"
    p.write_text("base: &b {radius: 0.2, v_max: 1.0, w_max: 1.5}\n")
    from exaug.pipeline.manifests import read_yaml

    p.write_text("a: &b {radius: 0.2, v_max: 1.0}\nb:\n  <<: *b\n  v_max: 2.0\n")
    assert read_yaml(p)["b"] == {"radius": 0.2, "v_max": 2.0}


# ----------------------------------------------------------------------------
# A full disk


def test_disk_full_while_writing_is_one_line_naming_the_path_and_nothing_is_published(tmp_path, monkeypatch):
    import zarr.storage._local as local

    real_put = local._put
    calls = {"n": 0}

    def put(path, value, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 3:  # a few chunks fit, then the disk is full (the OS names no file)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_put(path, value, *a, **kw)

    monkeypatch.setattr(local, "_put", put)
    src = tmp_path / "src"
    write_recon(src, frames=N)
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(ROBOT))
    out = tmp_path / "r.zarr"
    r = CliRunner().invoke(main, _ingest_args(tmp_path, src, robot, out))
    line = _one_line_error(r, 1)
    assert "No space left on device" in line and "disk is full" in line
    assert str(tmp_path) in line  # the chunk file being written
    assert not out.exists()

def test_disk_full_under_ingests_memory_maps_is_one_line_not_a_bus_error(tmp_path, monkeypatch):
    """Ingest's per-source arrays are memory maps; on a full disk a sparse map dies of SIGBUS at
    the first page the kernel cannot store.  Their blocks are reserved first, so the full disk
    surfaces at the reservation: one line naming the file."""
    import os

    import exaug.stages.ingest_common as ic

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ic.os, "posix_fallocate", full)
    src = tmp_path / "src"
    write_recon(src, frames=N)
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(ROBOT))
    out = tmp_path / "r.zarr"
    line = _one_line_error(CliRunner().invoke(main, _ingest_args(tmp_path, src, robot, out)), 1)
    assert "disk is full" in line and "rgb.npy" in line, line
    assert not out.exists()
    monkeypatch.undo()
    arr = ic.allocated_memmap(tmp_path / "a.npy", np.uint8, (64, 1024))
    st = os.stat(tmp_path / "a.npy")
    assert st.st_blocks * 512 >= st.st_size >= arr.nbytes  # every block reserved, none left sparse



# ----------------------------------------------------------------------------
# A damaged chunk (same size: the file manifest's sizes pass, the decoder does not)


def _ingested_store(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    write_recon(src, frames=N)
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(ROBOT))
    out = tmp_path / "r.zarr"
    r = CliRunner().invoke(main, _ingest_args(tmp_path, src, robot, out))
    assert r.exit_code == 0, r.output
    return out


def _damage_first_frame(store: Path) -> Path:
    """Scramble the compressed bytes of frame 0's inner chunk in its rgb shard; the size stays."""
    meta = EpisodeStore(store).data["rgb"].metadata.to_dict()
    per_shard = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])  # one-frame inner chunks
    shard = sorted(p for p in (store / "data" / "rgb" / "c").rglob("*") if p.is_file())[0]
    b = bytearray(shard.read_bytes())
    # The shard index (offset, nbytes per frame, then a crc32c) sits at the end: keep it valid.
    index = np.frombuffer(bytes(b[-4 - 16 * per_shard:-4]), "<u8").reshape(per_shard, 2)
    off, nb = int(index[0, 0]), int(index[0, 1])
    for i in range(off + 16, off + nb):  # past blosc's 16-byte header
        b[i] ^= 0xA5
    shard.write_bytes(bytes(b))
    return shard


def test_a_damaged_chunk_is_a_store_error_naming_store_array_and_chunk(tmp_path):
    store = _ingested_store(tmp_path)
    shard = _damage_first_frame(store)
    st = EpisodeStore(store)  # the sizes are intact: opening passes
    with pytest.raises(StoreError) as ei:
        st.frames(0, st.n_frames)
    msg = str(ei.value)
    assert str(store) in msg and "data/rgb" in msg and shard.relative_to(store).as_posix() in msg
    assert "\n" not in msg


def test_a_damaged_chunk_read_by_a_command_is_one_line_exit_1(tmp_path):
    store = _ingested_store(tmp_path)
    _damage_first_frame(store)
    r = CliRunner().invoke(main, ["depth", "--estimator", "selfsup", "--checkpoint",
                                  str(REPO / "models" / "depth_demo.pt"), "--episodes", str(store),
                                  "--out", str(tmp_path / "d.zarr"), "--device", "cpu"])
    line = _one_line_error(r, 1)
    assert str(store) in line and "data/rgb" in line and "cannot be decoded" in line
    assert not (tmp_path / "d.zarr").exists()


def test_two_target_cameras_with_one_name_are_refused_naming_both(tmp_path):
    """Shards are named by camera: a second camera of the same name would silently replace the first."""
    for f, fx in (("a.yaml", 30.0), ("b.yaml", 40.0)):
        (tmp_path / f).write_text(yaml.safe_dump(dict(CAMERA, fx=fx, name="same")))
    (tmp_path / "ds.yaml").write_text(yaml.safe_dump({
        "format": "recon", "source": "raw", "rate": 4.0, "robot": str(MANIFESTS / "robots" / "jackal.yaml"),
        "camera": str(MANIFESTS / "cameras" / "recon_elp_640.yaml"), "synth": {"seed": 3, "episodes": 1, "frames": 6}}))
    run = tmp_path / "run.yaml"
    run.write_text(yaml.safe_dump({"out": "out", "datasets": ["ds.yaml"], "target_cameras": ["a.yaml", "b.yaml"]}))
    line = _one_line_error(CliRunner().invoke(main, ["run", str(run)]), 2)
    assert "target_cameras[1]" in line and "a.yaml" in line and "b.yaml" in line and "'same'" in line, line
    assert not (tmp_path / "out").exists()


def test_a_second_run_manifest_into_one_out_is_refused_unless_overwrite(tmp_path):
    """Outputs are named by dataset and camera, not by manifest: two manifests sharing one out would
    replace each other's shards, each rebuilding what the other wrote."""
    (tmp_path / "ds.yaml").write_text(yaml.safe_dump({
        "format": "recon", "source": "raw", "rate": 4.0, "robot": str(MANIFESTS / "robots" / "jackal.yaml"),
        "camera": str(MANIFESTS / "cameras" / "recon_elp_640.yaml"), "synth": {"seed": 3, "episodes": 1, "frames": 6}}))
    for name in ("a.yaml", "b.yaml"):
        (tmp_path / name).write_text(yaml.safe_dump({"out": "out", "datasets": ["ds.yaml"]}))
    first = CliRunner().invoke(main, ["run", str(tmp_path / "a.yaml"), "--only", "synth"])
    assert first.exit_code == 0, first.output
    before = sorted(p.name for p in (tmp_path / "out").iterdir())
    line = _one_line_error(CliRunner().invoke(main, ["run", str(tmp_path / "b.yaml"), "--only", "synth"]), 2)
    assert "a.yaml" in line and "b.yaml" in line and "--overwrite" in line, line
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == before
    again = CliRunner().invoke(main, ["run", str(tmp_path / "a.yaml"), "--only", "synth"])
    assert again.exit_code == 0, again.output
    took = CliRunner().invoke(main, ["run", str(tmp_path / "b.yaml"), "--only", "synth", "--overwrite"])
    assert took.exit_code == 0, took.output


def test_a_checkpoint_written_to_a_full_disk_is_an_oserror_naming_it():
    """torch's own writer says 'RuntimeError: [enforce fail at inline_container.cc] unexpected pos'
    on a full disk; exaug's checkpoints say ENOSPC and the file (/dev/full: every write ENOSPC)."""
    import torch

    from exaug.pipeline.checkpoints import save_torch

    with pytest.raises(OSError) as ei:
        save_torch({"w": torch.zeros(1000)}, "/dev/full")
    assert ei.value.errno == errno.ENOSPC and ei.value.filename == "/dev/full"


def test_a_webdataset_tar_on_a_full_disk_fails_once_without_a_finaliser_traceback(monkeypatch):
    import gc
    import io

    from exaug.stages.export_formats import TarSink

    class Full(io.RawIOBase):
        def writable(self):
            return True

        def write(self, b):
            raise OSError(errno.ENOSPC, "No space left on device")

    unraisable = []
    monkeypatch.setattr("sys.unraisablehook", unraisable.append)
    with pytest.raises(OSError, match="No space"):
        with TarSink(Full()) as sink:
            sink.write({"__key__": "k", "png": b"x" * 20000})
    del sink
    gc.collect()
    assert unraisable == []


def _two_source_ingest(tmp_path: Path, out: Path, workers: int = 2) -> list[str]:
    """Ingest arguments for two RECON files (two partitions: ``--workers 2`` runs a process pool)."""
    src = tmp_path / "src"
    for k in range(2):
        write_recon(src, name=f"jackal_2019-08-02-16-23-30_0_r0{k}", frames=N, seed=k)
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump(ROBOT))
    return _ingest_args(tmp_path, src, robot, out) + ["--workers", str(workers)]


def _exaug(args: list[str], **kw):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "exaug", *args], capture_output=True, text=True, timeout=300, **kw)


def _one_line(proc, code: int) -> str:
    out = proc.stdout + proc.stderr
    assert proc.returncode == code, out
    assert "Traceback" not in out and "BrokenProcessPool" not in out, out
    lines = [ln for ln in out.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, out
    return lines[0]


@pytest.mark.parametrize("disk", ["tmpfs", "ext4", "file-size-limit"])
@pytest.mark.parametrize("workers", [1, 2])
def test_ingest_on_a_full_disk_is_one_line_naming_the_file_with_one_or_two_workers(tmp_path, small_disk, disk, workers):
    """The memory maps are reserved where they are written (with ``--workers 2``, in the workers):
    ENOSPC (a real 1 MB tmpfs or 4 MB ext4; or the kernel's file size limit, which needs no root)
    comes back naming the file, never a Bus error or a BrokenProcessPool traceback; nothing is
    published."""
    from conftest import file_size_limit

    if disk in ("tmpfs", "ext4"):
        root, kw, why = small_disk("1m" if disk == "tmpfs" else "4m", disk), {}, "disk is full"
    else:
        root, kw, why = tmp_path / "limited", {"preexec_fn": file_size_limit(512 << 10)}, "file size limit"
        root.mkdir()
    out = root / "r.zarr"
    line = _one_line(_exaug(_two_source_ingest(tmp_path, out, workers), **kw), 1)
    named = line.split(": ", 2)[1]  # a memory map (rgb.npy) or a chunk of the store being assembled
    assert named.startswith(f"{root}/.r.zarr.partial-") and why in line, line
    assert not out.exists()


@pytest.mark.parametrize("disk", ["tmpfs", "file-size-limit"])
def test_a_workers_full_disk_names_the_file_it_was_writing(tmp_path, small_disk, monkeypatch, disk):
    """numpy's writer reports a full disk as a short write ('65536 requested and 32240 written': no
    errno, no file) and zarr's raise ENOSPC without a file; the path is in the worker's frames, which
    do not cross the process boundary: the worker names the file and the cause on the error."""
    import subprocess
    import sys

    from conftest import file_size_limit
    from toy_stage import ToyStage

    from exaug.pipeline.executors import LocalExecutor
    from exaug.pipeline.runner import run_stage

    monkeypatch.setenv("EXAUG_TOY_ROWS", str(64 << 10))  # 512 KB a partition
    if disk == "tmpfs":
        root = small_disk("256k")
        with pytest.raises(OSError) as ei:
            run_stage(ToyStage(root / "a.zarr", params={"n_parts": 2}), LocalExecutor(2), progress=False)
        code, path = ei.value.errno, str(ei.value.filename)
    else:  # toy_stage.py ROOT 2: the chain on a pool of two, its error as Python prints it
        root = tmp_path
        r = subprocess.run([sys.executable, str(Path(__file__).with_name("toy_stage.py")), str(root), "2"],
                           preexec_fn=file_size_limit(256 << 10), capture_output=True, text=True, timeout=300)
        last = r.stderr.strip().splitlines()[-1]
        assert r.returncode == 1 and last.startswith("OSError: [Errno 27] File too large"), r.stderr
        code, path = errno.EFBIG, last.rsplit(": ", 1)[1].strip("'")
    assert code == (errno.ENOSPC if disk == "tmpfs" else errno.EFBIG)
    assert path.startswith(str(root)) and path.endswith("rows.npy"), path
    assert not (root / "a.zarr").exists()


def test_a_worker_killed_by_a_signal_is_one_line_naming_the_stage_and_the_signal(tmp_path, monkeypatch):
    """A worker the kernel kills (SIGBUS from a memory map whose pages could not be stored, the
    out-of-memory killer's SIGKILL) raises nothing; the pool's BrokenProcessPool becomes one
    StageError naming the stage, its output, the signal and the output's free space; nothing is
    published.  The SIGBUS is real: a page of a map past its file's end."""
    from toy_stage import ToyStage

    from exaug.pipeline.errors import StageError
    from exaug.pipeline.executors import LocalExecutor
    from exaug.pipeline.runner import run_stage

    monkeypatch.setenv("EXAUG_TOY_SIGBUS", "part-001")
    out = tmp_path / "a.zarr"
    with pytest.raises(StageError) as ei:
        run_stage(ToyStage(out, params={"n_parts": 4}), LocalExecutor(2), progress=False)
    msg = str(ei.value)
    assert "\n" not in msg and "toy:a.zarr" in msg and str(out) in msg, msg
    assert "killed by SIGBUS" in msg and "MiB free on" in msg and "nothing was published" in msg, msg
    assert not out.exists()
    monkeypatch.delenv("EXAUG_TOY_SIGBUS")  # the rerun resumes from the partitions that finished
    run_stage(ToyStage(out, params={"n_parts": 4}), LocalExecutor(2), progress=False)
    assert (out / "_stage.json").is_file()


@pytest.mark.parametrize("command", ["train", "export-webdataset", "export-gnm", "export-zarr2"])
@pytest.mark.parametrize("workers", [1, 2])
def test_a_full_disk_is_one_line_naming_the_file_for_train_and_every_export(tmp_path, small_disk, command, workers):
    """On a real full disk (a 64 KB tmpfs) train and each export format, in this process or on a
    pool of two: one line naming the file being written under the disk, exit 1; no finished run
    (train.json) or published export."""
    from exaug.trainer.synthetic import write_synthetic_shard

    shard = write_synthetic_shard(tmp_path / "shards" / "gs.zarr", episodes=2, frames=40, size=(16, 16),
                                  with_truth=False)
    disk = small_disk("64k")
    out = disk / "out"
    if command == "train":
        if workers == 2:
            pytest.skip("train has no process pool of partitions")
        cfg = {"shards": [str(shard)], "steps": 1, "batch_size": 2, "image_size": [16, 16], "workers": 0,
               "model": {"width": 0.25, "hidden": 8}, "log_every": 1, "checkpoint_every": 1, "threads": 1}
        (tmp_path / "train.yaml").write_text(yaml.safe_dump(cfg))
        args = ["train", str(tmp_path / "train.yaml"), "--out", str(out)]
    else:
        args = ["export", "--shard", str(shard), "--format", command.split("-")[1], "--out", str(out),
                "--workers", str(workers)]
    line = _one_line_error(CliRunner().invoke(main, args), 1)
    named = line.split(": ", 2)[1]
    assert named.startswith(str(disk)) and Path(named) != out and "disk is full" in line, line
    assert not (out / "train.json").exists() and not (out / "_stage.json").exists()


def test_a_manifest_error_crosses_a_process_pool_as_itself():
    """A worker's ManifestError reaches the user as that one line, not as a pool that cannot
    rebuild the error (BrokenProcessPool: 'A result has failed to un-serialize')."""
    import pickle

    e = pickle.loads(pickle.dumps(ManifestError("cam.yaml", "fx", "a number in [1e-3, 1e6] px")))
    assert isinstance(e, ManifestError) and (e.file, e.key) == ("cam.yaml", "fx")
    assert str(e) == "cam.yaml: key 'fx': a number in [1e-3, 1e6] px"
