"""Shard files: the direct writer gives zarr's own bytes; the one reader (``read_frames``, the trainer's
FrameReader) gives zarr's values and refuses damaged files the same way on both paths."""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import zarr

from exaug.pipeline import stores
from exaug.pipeline.errors import StoreError
from exaug.pipeline.stores import EPISODES_SCHEMA, EpisodeStore, StoreWriter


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


# ----------------------------------------------------------------------------
# One reader of the shard files, one damage check on both of its paths

SHARD = 4  # frames per shard of the store below


def _frames_store(root: Path) -> tuple[EpisodeStore, dict]:
    """A finished store of 11 frames: uint8 rgb (blosc, no shuffle) and float16 depth (blosc, shuffle),
    shards of 4 frames; frames 4-7 of rgb are all fill value (zarr writes no file for that shard)."""
    rng = np.random.default_rng(3)
    n = 11
    rgb = rng.integers(0, 256, (n, 6, 8, 3), dtype=np.uint8)
    rgb[4:8] = 0
    depth = (np.linspace(1, 4, 48).reshape(1, 6, 8) + rng.random((n, 1, 1))).astype(np.float16)
    depth[2] = np.nan
    arrays = {"rgb": rgb, "depth": depth}
    w = StoreWriter(root, EPISODES_SCHEMA, attrs={"dataset": "t"})
    for name, a in arrays.items():
        w.appender(f"data/{name}", a.shape, a.dtype, shard_frames=SHARD).append(a)
    w.write("meta/episode_ends", np.array([n]))
    w.close()
    (root / "_stage.json").write_text(json.dumps({"fingerprint": "test"}))
    return EpisodeStore(root), arrays


def _frame_reader(store: EpisodeStore, name: str = "rgb"):
    from exaug.trainer.dataset import FrameReader

    return FrameReader(store.path, f"data/{name}", store.data[name], store.files)


READERS = {
    "FrameReader": lambda st, i: _frame_reader(st)[i],
    "read_frames": lambda st, i: st.read_frames("rgb", i, i + 1)[0],
}


def test_both_readers_give_zarrs_values(tmp_path):
    """Across shards, a shard without a file (fill values), NaN frames, a multi-byte dtype: the
    trainer's single frames and read_frames' ranges are what zarr reads."""
    st, arrays = _frames_store(tmp_path / "s.zarr")
    assert not (st.path / "data/rgb/c/1/0/0/0").exists()
    for name, want in arrays.items():
        r = _frame_reader(st, name)
        assert r.fast
        for i in range(len(want)):
            assert np.array_equal(r[i], want[i], equal_nan=True), (name, i)
        for a, b in ((0, 11), (3, 9), (4, 8), (5, 5), (10, 11)):
            got = st.read_frames(name, a, b)
            assert got.dtype == want.dtype and np.array_equal(got, want[a:b], equal_nan=True), (name, a, b)
        assert np.array_equal(r[-1], np.asarray(st.data[name][-1]), equal_nan=True)  # zarr's indexing


def _rewrite_index(f: Path, change) -> None:
    """``change(index)`` on shard file ``f``'s (frames, 2) index, written back with a valid crc32c."""
    import google_crc32c

    raw = f.read_bytes()
    cut = len(raw) - 16 * SHARD - 4
    index = np.frombuffer(raw[cut:-4], "<u8").reshape(SHARD, 2).copy()
    change(index)
    f.write_bytes(raw[:cut] + index.tobytes() + google_crc32c.value(index.tobytes()).to_bytes(4, "little"))


def _flip_index_byte(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    raw[-4 - 16 * SHARD + 3] ^= 0xFF  # frame 0's offset: the same size, only the checksum sees it
    f.write_bytes(bytes(raw))


def _oversize_entry(f: Path) -> None:
    def change(index):
        index[1, 1] += 10 ** 6  # frame 1's chunk runs past the chunk data

    _rewrite_index(f, change)


def _wrong_frame_size(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    off = int(np.frombuffer(bytes(raw[-4 - 16 * SHARD:-4]), "<u8")[2])  # frame 1's offset
    raw[off + 4:off + 8] = (6 * 8 * 3 * 2).to_bytes(4, "little")  # its blosc header: two frames' bytes
    f.write_bytes(bytes(raw))


def _truncate(f: Path) -> None:
    f.write_bytes(f.read_bytes()[:16])


DAMAGE = {  # damage done to shard 2 (frames 8-10) after the store is opened: what both readers say
    "index checksum": (_flip_index_byte, r"cannot be decoded \(its shard index checksum does not match\)"),
    "entry past the data": (_oversize_entry, r"cannot be decoded \(the chunk runs past the end of the file\)"),
    "not one frame": (_wrong_frame_size, r"cannot be decoded \(288 bytes, not one frame's 144\)"),
    "truncated": (_truncate, r"is shorter than its shard index \(truncated\)"),
    "missing": (Path.unlink, r"is missing"),
}


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("damage", DAMAGE)
def test_both_readers_refuse_a_damaged_shard_file_alike(tmp_path, reader, damage):
    st, _arrays = _frames_store(tmp_path / "s.zarr")
    do, says = DAMAGE[damage]
    do(st.path / "data/rgb/c/2/0/0/0")
    with pytest.raises(StoreError, match=rf"^{re.escape(str(st.path))}: damaged store: array data/rgb: chunk file "
                                         rf"data/rgb/c/2/0/0/0 {says}; re-run the stage that writes it$"):
        READERS[reader](st, 9)


def test_an_absent_shard_file_the_manifest_does_not_list_is_fill_values(tmp_path):
    st, arrays = _frames_store(tmp_path / "s.zarr")
    (st.path / "data/rgb/c/2/0/0/0").unlink()
    files = {k: v for k, v in st.files.items() if k != "data/rgb/c/2/0/0/0"}
    from exaug.trainer.dataset import FrameReader

    for files_ in (files, None):
        r = FrameReader(st.path, "data/rgb", st.data["rgb"], files_)
        assert not r[9].any() and np.array_equal(r[0], arrays["rgb"][0])
    st.files = files
    assert not st.read_frames("rgb", 8, 11).any()
