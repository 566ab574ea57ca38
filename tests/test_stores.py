"""Store writing: the direct shard-file writer gives zarr's own bytes."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
import zarr

from exaug.pipeline import stores
from exaug.pipeline.stores import EPISODES_SCHEMA, StoreWriter


def _files(root: Path) -> dict:
    out = {}
    for r, _d, fs in os.walk(root):
        for f in fs:
            p = Path(r) / f
            out[p.relative_to(root).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _assert_zarrs_bytes(direct: Path, via_zarr: Path) -> None:
    got, want = _files(direct), _files(via_zarr)
    differ = sorted(k for k in got.keys() | want.keys() if got.get(k) != want.get(k))
    assert not differ, (f"zarr {zarr.__version__} writes other shard bytes than ShardFileWriter "
                        f"({', '.join(differ)}): update the encoder (pipeline/stores.py) or the zarr pin "
                        "(pyproject.toml)")


def _write(root: Path, arrays: dict, shard_frames: int) -> None:
    w = StoreWriter(root, EPISODES_SCHEMA, attrs={"dataset": "t"})
    for name, a in arrays.items():
        ap = w.appender(name, a.shape, a.dtype, shard_frames=shard_frames)
        for i in range(0, len(a), 3):  # rows arrive in pieces, as stages append them
            ap.append(a[i:i + 3])
    w.close()


def test_direct_shard_files_are_zarrs_bytes(tmp_path, monkeypatch):
    """Every per-frame dtype the stages write (uint8 images, bool masks, float16 depth, float32),
    with frames and whole shards of fill values (left out, as zarr leaves them out), a last shard
    that is not full, -0.0 in a float array: every file equals what zarr-python writes itself."""
    rng = np.random.default_rng(0)
    n = 11
    img = rng.integers(0, 256, (n, 6, 8, 3), dtype=np.uint8)
    img[1] = 0                                    # one frame of fill value
    img[4:8] = 0                                  # a whole shard of them: no file
    valid = rng.random((n, 6, 8)) > 0.3
    valid[0] = False
    depth = (np.linspace(1, 4, 48).reshape(1, 6, 8) + rng.random((n, 1, 1))).astype(np.float16)
    depth[2] = np.nan                             # NaN is the float fill value
    depth[3, 0, 0] = np.nan
    feat = rng.standard_normal((n, 5)).astype(np.float32)
    feat[6] = -0.0                                # not the fill (NaN), written
    arrays = {"data/rgb": img, "data/valid": valid, "data/depth": depth, "data/feat": feat}
    direct = tmp_path / "direct.zarr"
    _write(direct, arrays, shard_frames=4)
    monkeypatch.setattr(stores.ShardFileWriter, "for_array", classmethod(lambda cls, a, f: None))
    via_zarr = tmp_path / "zarr.zarr"
    _write(via_zarr, arrays, shard_frames=4)
    want = _files(via_zarr)
    assert "data/rgb/c/1/0/0/0" not in want and "data/rgb/c/2/0/0/0" in want  # the cases are there
    _assert_zarrs_bytes(direct, via_zarr)


def test_direct_shard_files_of_chunked_rows_are_zarrs_bytes(tmp_path, monkeypatch):
    """The ragged clouds' layout (inner chunks of many rows, the last one past the array's end,
    padded with the fill value as zarr pads it): zarr's bytes too, and zarr reads the values back."""
    rng = np.random.default_rng(1)
    pts = rng.standard_normal((103, 3)).astype(np.float32)
    pts[20:30] = np.nan  # a chunk of fill values

    def write(root):
        w = StoreWriter(root, EPISODES_SCHEMA, attrs={"dataset": "t"})
        ap = w.appender("clouds/points", pts.shape, np.float32, chunk_frames=10, shard_frames=40)
        for i in range(0, len(pts), 7):
            ap.append(pts[i:i + 7])
        w.close()
        return ap

    assert write(tmp_path / "direct.zarr").direct is not None
    monkeypatch.setattr(stores.ShardFileWriter, "for_array", classmethod(lambda cls, a, f: None))
    write(tmp_path / "zarr.zarr")
    _assert_zarrs_bytes(tmp_path / "direct.zarr", tmp_path / "zarr.zarr")
    got = np.asarray(zarr.open_group(str(tmp_path / "direct.zarr"), mode="r")["clouds/points"][:])
    assert np.array_equal(got, pts, equal_nan=True)


def test_a_forked_child_writes_with_its_own_encoding_threads(tmp_path):
    """The encoder's thread pool made in the parent (a stage's finalize) is not the child's: a
    forked worker that writes a store still finishes (a pool without threads would wait forever)."""
    import multiprocessing as mp

    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (6, 4, 4, 3), dtype=np.uint8)
    _write(tmp_path / "parent.zarr", {"data/rgb": img}, shard_frames=4)  # makes the pool here
    assert stores._POOL is not None
    p = mp.get_context("fork").Process(target=_write, args=(tmp_path / "child.zarr", {"data/rgb": img}, 4))
    p.start()
    p.join(60)
    assert p.exitcode == 0
    assert _files(tmp_path / "child.zarr") == _files(tmp_path / "parent.zarr")
