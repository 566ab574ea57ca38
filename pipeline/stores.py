"""Zarr v3 stores in the replay-buffer layout: writing whole shards, reading frames.

Every store this project writes looks like::

    NAME.zarr/
        zarr.json            attributes: schema, fingerprint, provenance, ...
        data/<key>           arrays sharing the first axis (frames)
        meta/episode_ends    (E,) int64, cumulative: episode e is frames
                             [episode_ends[e-1], episode_ends[e])
        meta/<key>           per-episode or ragged-offset arrays
        _files.json          every other file with its size and sha256 (integrity.py);
                             readers check the sizes on open
        _stage.json          the runner's report; present only when finished

Writers (:class:`StoreWriter`) fill arrays front to back and write whole zarr
shards only, one writer per store, so no shard is ever read-modify-written and two
runs with the same inputs write the same bytes.  Readers (:class:`ReplayStore`
and subclasses) refuse unfinished stores and unknown schemas.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import google_crc32c
import numcodecs.blosc
import numpy as np
import zarr
from zarr.codecs import BloscCodec

from exaug.pipeline import zarr_decode
from exaug.pipeline.errors import InputError, StoreError
from exaug.pipeline.integrity import check_files, hash_file, write_manifest
from exaug.pipeline.schemas import (  # noqa: F401 - re-exported: writers name schemas through stores
    CLOUD_CHUNK_POINTS,
    CLOUD_OFFSETS,
    CLOUD_POINTS,
    CLOUD_SHARD_POINTS,
    CLOUD_WEIGHTS,
    CLOUDS_SCHEMA,
    DEFAULT_HEIGHT_BAND,
    DEFAULT_PAIR_WINDOW,
    DEPTH_SCHEMA,
    EPISODES_SCHEMA,
    SHARD_SCHEMA,
    jgeo_reach,
    pair_window,
    trainer_v_max,
)

zarr_decode.install()  # a damaged chunk is a StoreError naming store, array and chunk

#: Frames per zarr shard for per-frame image-like arrays (chunks are one frame).
DEFAULT_SHARD_FRAMES = 256


def default_compressor(dtype=None):
    """Blosc-zstd.  Bytes (images, masks) get level 1 without shuffling: measured on
    416x128 frames it is 1.5x faster than level 3 + bitshuffle and compresses better
    (0.69 vs 0.94), and image writing is what finalize spends its time on.  Wider
    types (depth, poses) keep byte shuffling, which is what makes floats compress."""
    if dtype is not None and np.dtype(dtype).itemsize == 1:
        return BloscCodec(cname="zstd", clevel=1, shuffle="noshuffle")
    return BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")


class ShardFileWriter:
    """Writes whole shard files of an array StoreWriter creates with shards (per-frame arrays:
    one-frame inner chunks; the ragged clouds: chunks of points) without zarr's machinery, byte for
    byte what zarr writes (``tests/test_stores.py``).

    zarr-python encodes each inner chunk through its async codec pipeline, about 2.5 ms a frame:
    most of every stage's finalize, which runs serially in the driver.  This encodes the same way:
    an inner chunk past the array's end padded with the fill value, the ``bytes`` codec's C-order
    little-endian bytes, ``numcodecs.Blosc`` from the array's own codec configuration (as zarr's
    BloscCodec calls it); it leaves out inner chunks that are all fill value (zarr's
    ``write_empty_chunks=False`` inside shards), writes the chunks in order (zarr's Morton order of
    a (k, 1, ...) shard grid), then the (offset, nbytes) uint64 index and its crc32c, and writes no
    file for a shard without chunks.  :meth:`for_array` is None for any other layout (zarr writes)."""

    def __init__(self, array: zarr.Array, folder: Path, rows_per_shard: int, rows_per_chunk: int, dtype, sep: str,
                 blosc_config: dict | None):
        self.folder = Path(folder)
        self.per, self.chunk, self.dtype, self.sep = rows_per_shard, rows_per_chunk, dtype, sep
        self.tail = "".join(f"{sep}0" for _ in array.shape[1:])
        self.codec = None
        if blosc_config is not None:
            shuffle = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}[blosc_config["shuffle"]]
            cfg = {k: blosc_config[k] for k in ("cname", "clevel", "blocksize", "typesize")}
            self.codec = numcodecs.Blosc.from_config({**cfg, "shuffle": shuffle})
        self.fill = np.asarray(array.fill_value, dtype)

    @classmethod
    def for_array(cls, array: zarr.Array, folder: Path) -> "ShardFileWriter | None":
        lay = shard_layout(array, folder)
        if lay is None:
            return None
        per, chunk, dtype, sep, blosc = lay
        if blosc is not None and not {"cname", "clevel", "blocksize", "typesize", "shuffle"} <= set(blosc):
            return None
        return cls(array, folder, per, chunk, dtype, sep, blosc)

    def _is_fill(self, block: np.ndarray) -> bool:
        """zarr's ``all_equal``: NaN equals NaN; a 0.0 float fill is compared bit for bit."""
        fill = self.fill
        if block.dtype.kind == "f" and fill == 0.0:
            u = f"u{block.dtype.itemsize}"
            return bool((block.view(u) == fill.view(u)).all())
        return bool(np.array_equal(block, np.broadcast_to(fill, block.shape), equal_nan=block.dtype.kind in "fc"))

    def write(self, shard: int, rows: np.ndarray) -> None:
        """Shard ``shard``'s file from ``rows``: its first len(rows) <= rows-per-shard rows (fewer only
        for the array's last shard)."""
        empty = np.iinfo(np.uint64).max
        index = np.full((self.per // self.chunk, 2), empty, "<u8")
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        c = self.chunk
        blocks = []
        for j in range(-(-len(rows) // c)):
            block = rows[j * c:(j + 1) * c]
            if len(block) < c:  # past the array's end: zarr encodes the whole chunk, padded with fill
                pad = np.empty((c,) + rows.shape[1:], self.dtype)
                pad[...] = self.fill
                pad[:len(block)] = block
                block = pad
            if not self._is_fill(block):
                blocks.append((j, block.reshape(-1).view(np.uint8)))
        if self.codec is not None and len(blocks) > 1:
            # blosc releases the GIL: the driver's finalize compresses on every core (the workers
            # are idle meanwhile); each chunk is compressed alone, so the bytes are the same
            encoded = list(_encode_pool().map(lambda jb: self.codec.encode(jb[1]), blocks))
        else:
            encoded = [self.codec.encode(b) if self.codec is not None else b.tobytes() for _, b in blocks]
        off = 0
        for (j, _), enc in zip(blocks, encoded):
            index[j] = (off, len(enc))
            off += len(enc)
        path = self.folder / f"c{self.sep}{shard}{self.tail}"
        if not encoded:
            path.unlink(missing_ok=True)
            return
        raw_index = index.tobytes()
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as f:
            for enc in encoded:
                f.write(enc)
            f.write(raw_index)
            f.write(google_crc32c.value(raw_index).to_bytes(4, "little"))


_POOL = None


def _forget_pool() -> None:
    global _POOL
    _POOL = None  # a forked child has the pool object but not its threads


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _encode_pool():
    """The threads that compress shard files' chunks (one per core, made once per process; in a
    partition's worker, its share of the cores: ``OMP_NUM_THREADS``, which the executors set)."""
    global _POOL
    if _POOL is None:
        n = os.cpu_count() or 1
        try:
            n = min(n, int(os.environ.get("OMP_NUM_THREADS") or n))
        except ValueError:
            pass
        _POOL = ThreadPoolExecutor(max(1, min(8, n)), thread_name_prefix="exaug-encode")
    return _POOL


#: An absent inner chunk's (offset, nbytes) in a shard index (zarr: all fill values).
_NO_CHUNK = 2 ** 64 - 1


class ShardFileReader:
    """Reads frames straight from the shard files of a per-frame array StoreWriter writes (what
    :class:`ShardFileWriter` writes with one-frame inner chunks): the one reader of them, behind
    :meth:`ReplayStore.read_frames` (frame ranges) and the trainer's ``FrameReader`` (random single
    frames).  zarr-python re-reads a shard's index and runs its async machinery once per one-frame
    chunk (1-4 ms a frame, more when the cores are busy); this reads and verifies each shard's index
    once (cached), then a range's chunk bytes in one read, and decodes them as zarr does (zarr v3's
    sharding format: the same values, tested).  :meth:`for_array` is None for any other layout.

    The one damage check, each a :class:`StoreError` naming the store, the array and the file: a
    shard file that is absent but listed in the store's manifest (``files``, ``_files.json``) is
    missing (absent and unlisted: zarr wrote no file, the frames are fill values); a file shorter
    than its index is truncated; an index whose crc32c does not match, a chunk entry running past
    the chunk data, or a chunk that does not decode to exactly one frame's bytes cannot be decoded."""

    def __init__(self, store: Path, name: str, array: zarr.Array, frames_per_shard: int, dtype, sep: str,
                 blosc: bool, files: dict | None = None):
        self.store, self.name, self.files = Path(store), name, files
        self.per, self.dtype, self.blosc = frames_per_shard, dtype, blosc
        self.shape = tuple(array.shape[1:])
        self.frame_bytes = dtype.itemsize * int(np.prod(self.shape))
        self.fill = array.fill_value
        self.key = f"{name}/c{sep}{{}}" + "".join(f"{sep}0" for _ in self.shape)
        self.index_bytes = 16 * frames_per_shard + 4  # (offset, nbytes) uint64 per inner chunk, then a crc32c
        self.indexes: dict[int, tuple[Path, int, list] | None] = {}

    @classmethod
    def for_array(cls, store: str | Path, name: str, array: zarr.Array,
                  files: dict | None = None) -> "ShardFileReader | None":
        """The reader of array ``name`` (its path in ``store``, e.g. ``data/image``) when it has
        :func:`shard_layout` with one-frame inner chunks; None for any other layout (zarr reads)."""
        lay = shard_layout(array, Path(store) / name)
        if lay is None or lay[1] != 1:
            return None
        per, _chunk, dtype, sep, blosc = lay
        return cls(Path(store), name, array, per, dtype, sep, blosc is not None, files)

    def _damaged(self, rel: str, what: str) -> StoreError:
        return StoreError(f"{self.store}: damaged store: array {self.name}: chunk file {rel} {what}; "
                          "re-run the stage that writes it")

    def _index(self, shard: int) -> tuple[Path, int, list] | None:
        """(file, where its chunk data ends, its verified index as [offset, nbytes] pairs) of shard
        ``shard``, read once; None when zarr wrote no file for it (all fill values)."""
        if shard in self.indexes:
            return self.indexes[shard]
        rel = self.key.format(shard)
        f = self.store / rel
        try:
            fh = open(f, "rb")
        except FileNotFoundError:
            if self.files is not None and rel in self.files:
                raise self._damaged(rel, "is missing") from None
            self.indexes[shard] = None
            return None
        with fh:
            size = fh.seek(0, 2)
            if size < self.index_bytes:
                raise self._damaged(rel, "is shorter than its shard index (truncated)")
            fh.seek(size - self.index_bytes)
            raw = fh.read(self.index_bytes)
        if google_crc32c.value(raw[:-4]) != int.from_bytes(raw[-4:], "little"):
            raise self._damaged(rel, "cannot be decoded (its shard index checksum does not match)")
        entry = (f, size - self.index_bytes, np.frombuffer(raw[:-4], "<u8").reshape(-1, 2).tolist())
        self.indexes[shard] = entry
        return entry

    def read(self, a: int, b: int) -> np.ndarray:
        """Frames [a, b) (0 <= a <= b <= the array's length) as an array of the on-disk dtype."""
        out = np.empty((b - a,) + self.shape, self.dtype)
        per = self.per
        for shard in range(a // per, (b - 1) // per + 1 if b > a else 0):
            lo, hi = max(a, shard * per), min(b, (shard + 1) * per)
            entry = self._index(shard)
            if entry is None:
                out[lo - a:hi - a] = self.fill
                continue
            f, data_end, index = entry
            chunks = index[lo - shard * per:hi - shard * per]
            used = [(off, nb) for off, nb in chunks if off != _NO_CHUNK]
            raw, start = b"", 0
            if used:
                start = min(off for off, _ in used)
                end = min(max(off + nb for off, nb in used), data_end)  # never reads past the data
                try:
                    with open(f, "rb") as fh:
                        fh.seek(min(start, data_end))
                        raw = fh.read(max(0, end - start))  # the frames' bytes, in one read
                except FileNotFoundError:
                    raise self._damaged(self.key.format(shard), "is missing") from None
            for i, (off, nb) in enumerate(chunks, lo - a):
                if off == _NO_CHUNK:
                    out[i] = self.fill
                    continue
                try:
                    self._decode(raw[off - start:off - start + nb], nb, out[i:i + 1])
                except (RuntimeError, ValueError, TypeError) as e:
                    reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                    raise self._damaged(self.key.format(shard), f"cannot be decoded ({reason})") from None
        return out

    def _decode(self, chunk: bytes, nbytes: int, row: np.ndarray) -> None:
        """One frame's chunk bytes into ``row`` (``out[i:i + 1]``): ValueError unless they are one
        frame's (blosc: its header says so), the codec's own error where they do not decode."""
        if len(chunk) != nbytes:
            raise ValueError("the chunk runs past the end of the file")
        if self.blosc:
            # blosc's 16-byte header: version, flags, typesize, then nbytes (uint32 LE)
            size = int.from_bytes(chunk[4:8], "little") if len(chunk) >= 16 else -1
            if size != self.frame_bytes:
                raise ValueError(f"{size} bytes, not one frame's {self.frame_bytes}")
            numcodecs.blosc.decompress(chunk, row)  # straight into the frame's row
        else:
            if len(chunk) != self.frame_bytes:
                raise ValueError(f"{len(chunk)} bytes, not one frame's {self.frame_bytes}")
            row[...] = np.frombuffer(chunk, self.dtype).reshape(row.shape)


def array_spec(shape: tuple, dtype, per_frame: bool = False, shard_frames: int = DEFAULT_SHARD_FRAMES,
               chunk_frames: int | None = None) -> dict:
    """The arguments of zarr's ``create_array`` for every array StoreWriter writes: ``per_frame``
    arrays (images, depth) get chunks of ``chunk_frames`` (default one) frames inside shards of
    ``shard_frames``; small arrays get a single chunk."""
    shape = tuple(int(s) for s in shape)
    n = shape[0] if shape else 1
    if per_frame:
        cf = chunk_frames or 1
        chunks = (cf,) + shape[1:]
        sf = max(cf, (min(shard_frames, max(n, 1)) // cf) * cf)
        shards = (sf,) + shape[1:]
    else:
        chunks = (max(n, 1),) + shape[1:] if shape else ()
        shards = None
    return {"shape": shape, "dtype": dtype, "chunks": chunks, "shards": shards,
            "compressors": default_compressor(dtype), "fill_value": 0 if np.dtype(dtype).kind != "f" else np.nan}


def _metadata_key(array: zarr.Array) -> str:
    """The array's zarr metadata as canonical JSON: two arrays with the same one have the same shard bytes for
    the same values."""
    return json.dumps(array.metadata.to_dict(), sort_keys=True, default=str)


def _link_or_copy(src: Path, dest: Path) -> None:
    """``dest`` as a second name of ``src`` (a hard link: no bytes move, and ``src`` stays for a
    resumed finalize), or a copy where the filesystem has no hard links."""
    try:
        os.link(src, dest)
    except OSError:
        shutil.copyfile(src, dest)


PART_SHARDS = "_shards.json"


class PartShards:
    """The zarr shards a partition encodes itself: the shards of per-frame arrays that lie wholly
    inside its frames [a, b) of an n-frame store, written by :class:`ShardFileWriter` into its own
    folder (``FOLDER/<array>/c/...``, the store's own names) with their sizes and sha256s in
    ``FOLDER/_shards.json``, so that the store's finalize only links the files into place
    (:meth:`ArrayAppender.append_part`) and hashes nothing.  The bytes are the driver's: the
    same writer, on an array of the same metadata (:func:`array_spec` of the store's full shape).

    >>> ps = PartShards(work, a, b, n)
    >>> left = ps.encode("data/depth", depth_rows, np.float16)   # rows of the partly covered shards
    >>> np.save(work / "depth.npy", left); ps.close()
    """

    def __init__(self, folder: Path, a: int, b: int, n: int):
        self.folder, self.a, self.b, self.n = Path(folder), int(a), int(b), int(n)
        self.info: dict[str, dict] = {}

    def encode(self, name: str, rows: np.ndarray, dtype=None, shard_frames: int = DEFAULT_SHARD_FRAMES,
               chunk_frames: int | None = None) -> np.ndarray:
        """Encode the whole shards among ``rows`` (frames [a, b) of per-frame array ``name``); returns
        the rows left to the driver: those before the first whole shard, then those after the last."""
        rows = np.asarray(rows, dtype=dtype)
        a, b, n = self.a, self.b, self.n
        if len(rows) != b - a:
            raise ValueError(f"{name}: {len(rows)} rows for frames [{a}, {b})")
        arr = zarr.create_array(zarr.storage.MemoryStore(), name="x",
                                **array_spec((n,) + rows.shape[1:], rows.dtype, True, shard_frames, chunk_frames))
        per = arr.shards[0] if arr.shards else 0
        first = -(-a // per) if per else 0
        shards = [s for s in range(first, -(-n // per) if per else 0) if min((s + 1) * per, n) <= b]
        folder = self.folder / name
        writer = None
        if shards:
            folder.mkdir(parents=True, exist_ok=True)
            writer = ShardFileWriter.for_array(arr, folder)
        if writer is None:
            return rows
        files = {}
        for s in shards:
            writer.write(s, rows[s * per - a:min((s + 1) * per, n) - a])
            rel = f"c{writer.sep}{s}{writer.tail}"
            if (folder / rel).is_file():
                size, digest = hash_file(folder / rel, fsync=True)
                files[rel] = {"size": size, "sha256": digest}
        lo, hi = shards[0] * per, min((shards[-1] + 1) * per, n)
        self.info[name] = {"shards": shards, "head": lo - a, "tail": b - hi, "files": files,
                           "metadata": _metadata_key(arr)}
        return np.concatenate([rows[:lo - a], rows[hi - a:]])

    def close(self) -> None:
        """Write ``_shards.json`` (nothing when no shard was encoded)."""
        if self.info:
            tmp = self.folder / f"{PART_SHARDS}.tmp"
            tmp.write_text(json.dumps(self.info, sort_keys=True))
            os.replace(tmp, self.folder / PART_SHARDS)

    @staticmethod
    def read(folder: Path) -> dict:
        """{array: what the partition encoded} of ``folder`` (empty: it encoded nothing)."""
        p = Path(folder) / PART_SHARDS
        return json.loads(p.read_text()) if p.is_file() else {}


class ArrayAppender:
    """Appends rows to a pre-sized zarr array, writing whole shards only (per-frame arrays of
    StoreWriter's layout through :class:`ShardFileWriter`, others through zarr)."""

    def __init__(self, array: zarr.Array, rows_per_write: int, folder: Path | None = None,
                 known: dict | None = None, name: str | None = None):
        self.array = array
        self.rows_per_write = rows_per_write
        self.buf: list[np.ndarray] = []
        self.buffered = 0
        self.written = 0
        self.direct = ShardFileWriter.for_array(array, folder) if folder is not None else None
        self.known = known if known is not None else {}
        self.name = name or array.path

    def append_part(self, folder: Path, rows: np.ndarray) -> None:
        """Append a partition's rows: those of the zarr shards it encoded itself
        (:class:`PartShards`, recorded in ``folder``'s ``_shards.json``) by taking its shard files,
        and ``rows``, the ones it left (the shards its frame range covers in part: its head, then
        its tail), as :meth:`append` does.  A partition that encoded nothing: ``append(rows)``."""
        info = PartShards.read(folder).get(self.name)
        if info is None:
            self.append(rows)
            return
        if info["metadata"] != _metadata_key(self.array):
            raise StoreError(f"{folder}: its shards of {self.name} were encoded for another layout of the array; "
                             "remove the partial folder and run again")
        rows = np.asarray(rows)
        head = int(info["head"])
        if len(rows) != head + int(info["tail"]):
            raise StoreError(f"{folder}: {len(rows)} rows of {self.name} left, its _shards.json says "
                             f"{head} + {info['tail']}")
        self.append(rows[:head])
        for shard in info["shards"]:
            self._adopt(folder, int(shard), info["files"])
        self.append(rows[head:])

    def _adopt(self, folder: Path, shard: int, files: dict) -> None:
        d = self.direct
        if d is None or self.buffered or self.written != shard * d.per:
            raise StoreError(f"{folder}: shard {shard} of {self.name} does not follow the rows before it "
                             f"({self.written} written, {self.buffered} buffered)")
        rel = f"c{d.sep}{shard}{d.tail}"
        dest = d.folder / rel
        ent = files.get(rel)
        dest.unlink(missing_ok=True)
        if ent is not None:  # None: every chunk was fill values, and zarr writes no file
            dest.parent.mkdir(parents=True, exist_ok=True)
            _link_or_copy(Path(folder) / self.name / rel, dest)
            self.known[f"{self.name}/{rel}"] = ent
        self.written = min(self.array.shape[0], (shard + 1) * d.per)

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=self.array.dtype)
        if rows.shape[1:] != self.array.shape[1:]:
            raise ValueError(f"{self.array.path}: rows of shape {rows.shape[1:]}, expected {self.array.shape[1:]}")
        self.buf.append(rows)
        self.buffered += len(rows)
        while self.buffered >= self.rows_per_write:
            self._flush(self.rows_per_write)

    def _flush(self, n: int) -> None:
        block = np.concatenate(self.buf) if len(self.buf) > 1 else self.buf[0]
        d = self.direct
        if d is not None and self.written % d.per == 0 and (n == d.per or self.written + n == self.array.shape[0]):
            d.write(self.written // d.per, block[:n])  # a whole shard (or the array's last)
        else:
            self.array[self.written:self.written + n] = block[:n]
        self.written += n
        rest = block[n:]
        self.buf = [rest] if len(rest) else []
        self.buffered = len(rest)

    def close(self) -> None:
        if self.buffered:
            self._flush(self.buffered)
        if self.written != self.array.shape[0]:
            raise ValueError(f"{self.array.path}: wrote {self.written} rows, sized for {self.array.shape[0]}")


class StoreWriter:
    """Create a store and fill it array by array.

    >>> w = StoreWriter(path, EPISODES_SCHEMA, attrs={...})
    >>> rgb = w.appender("data/rgb", (N, 128, 416, 3), np.uint8, per_frame=True)
    >>> rgb.append(frames); ...; w.close()
    """

    def __init__(self, path: str | Path, schema: str, attrs: dict[str, Any] | None = None):
        self.path = Path(path)
        self.root = zarr.open_group(str(self.path), mode="w", zarr_format=3)
        # Canonical attributes (keys sorted at every depth): the same store must have the same
        # zarr.json whether its dicts came from a fresh partition or from a resumed one's
        # _part.json (read back with sorted keys).
        self.root.attrs.update(json.loads(json.dumps({"schema": schema, **(attrs or {})}, default=_jsonable,
                                                     sort_keys=True)))
        self.appenders: list[ArrayAppender] = []
        #: size and sha256 of files hashed where they were written (adopted, copied): not hashed again
        self.known: dict[str, dict] = {}

    def create(self, name: str, shape: tuple, dtype, per_frame: bool = False,
               shard_frames: int = DEFAULT_SHARD_FRAMES, chunk_frames: int | None = None) -> zarr.Array:
        """Create an array (see :func:`array_spec`)."""
        return self.root.create_array(name, **array_spec(shape, dtype, per_frame, shard_frames, chunk_frames))

    def appender(self, name: str, shape: tuple, dtype, per_frame: bool = True, **kw) -> ArrayAppender:
        arr = self.create(name, shape, dtype, per_frame=per_frame, **kw)
        rows = arr.shards[0] if arr.shards else max(shape[0], 1)
        ap = ArrayAppender(arr, rows, self.path / name, known=self.known, name=name)
        self.appenders.append(ap)
        return ap

    def copy_array(self, name: str, src: "ReplayStore", src_name: str | None = None) -> bool:
        """Array ``name`` as a file-for-file copy of ``src``'s array ``src_name`` (default ``name``),
        already created here with :meth:`create`: its chunk files copied, their sizes and sha256s
        taken from ``src``'s manifest.  True when done; False (nothing copied: the caller writes the
        values) unless both arrays have the same metadata, so that the files are the bytes the
        writer would encode from the same values, and ``src`` lists every file of the array."""
        src_name = src_name or name
        mine = self.root[name]
        theirs = src.root[src_name]
        if mine.metadata.to_dict() != theirs.metadata.to_dict() or src.files is None:
            return False
        prefix = f"{src_name}/"
        files = {rel[len(prefix):]: ent for rel, ent in src.files.items()
                 if rel.startswith(prefix) and rel[len(prefix):] != "zarr.json"}
        if any("/zarr.json" in rel for rel in files):
            return False  # a group, not one array
        for rel, ent in sorted(files.items()):
            dest = self.path / name / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src.path / src_name / rel, dest)
            self.known[f"{name}/{rel}"] = ent
        return True

    def write(self, name: str, values: np.ndarray) -> None:
        """Write a small array in one go (a single chunk)."""
        values = np.asarray(values)
        arr = self.create(name, values.shape, values.dtype, per_frame=False)
        if values.size:
            arr[...] = values

    def copy_ragged(self, n_points: int, src: "ReplayStore") -> bool:
        """The ragged cloud arrays of ``n_points`` points (:meth:`write_ragged`'s) as file-for-file
        copies of ``src``'s (a clouds store, whose :meth:`write_ragged` wrote them from the same
        values); False, and nothing left here, where its arrays have another layout (the caller then
        writes them with :meth:`write_ragged`)."""
        made = []
        for name, shape in ((CLOUD_POINTS, (n_points, 3)), (CLOUD_WEIGHTS, (n_points,))):
            self.create(name, shape, np.float32, per_frame=True, chunk_frames=CLOUD_CHUNK_POINTS,
                        shard_frames=CLOUD_SHARD_POINTS)
            made.append(name)
            if name not in src.root or not self.copy_array(name, src):
                for m in made:
                    del self.root[m]
                return False
        return True

    def ragged_appenders(self, n_points: int) -> tuple[ArrayAppender, ArrayAppender]:
        """The appenders of the ragged cloud arrays ``clouds/points`` (P, 3) and ``clouds/weights`` (P,)."""
        pa = self.appender(CLOUD_POINTS, (n_points, 3), np.float32, per_frame=True,
                           chunk_frames=CLOUD_CHUNK_POINTS, shard_frames=CLOUD_SHARD_POINTS)
        wa = self.appender(CLOUD_WEIGHTS, (n_points,), np.float32, per_frame=True,
                           chunk_frames=CLOUD_CHUNK_POINTS, shard_frames=CLOUD_SHARD_POINTS)
        return pa, wa

    def write_ragged(self, n_points: int, blocks) -> None:
        """The ragged cloud arrays ``clouds/points`` (P, 3) and ``clouds/weights`` (P,), float32,
        from ``blocks``: an iterable of {"points", "weights"} in frame order (offsets are the caller's)."""
        pa, wa = self.ragged_appenders(n_points)
        for z in blocks:
            pa.append(np.asarray(z["points"], np.float32).reshape(-1, 3))
            wa.append(np.asarray(z["weights"], np.float32).reshape(-1))
            if hasattr(z, "close"):  # an np.load of a part file
                z.close()

    def close(self) -> None:
        for ap in self.appenders:
            ap.close()
        with warnings.catch_warnings():
            # Consolidated metadata is a zarr-python extension of v3; we write and read it ourselves.
            warnings.simplefilter("ignore")
            zarr.consolidate_metadata(str(self.path))
        # The record readers check on open (a missing chunk would otherwise read as fill values).
        write_manifest(self.path, known=self.known)


def _jsonable(o):
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(type(o).__name__)


def store_height_band(store) -> tuple[float, float]:
    """The body height band [lo, hi] m of a clouds or shard store: its ``height_band`` attribute,
    the band its J_geo clouds were cut to (the clouds stage records it).  The trainer's J_geo,
    t_gt and collision checks and the true-view stage use the same band, so it is read here,
    never restated.  InputError when the store does not say."""
    band = store.attrs.get("height_band")
    ok = (isinstance(band, (list, tuple)) and len(band) == 2
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in band))
    if not ok or not band[0] < band[1]:
        raise InputError(store.path, f"a 'height_band' attribute [lo, hi] m with lo < hi, got {band!r}")
    return float(band[0]), float(band[1])


class ReplayStore:
    """Read access to a finished store of a given schema.

    ``data[key]`` are zarr arrays (index them to read), ``episode_ends`` is an
    int64 numpy array, ``attrs`` the store attributes as a dict.
    """

    SCHEMA: str | None = None
    # zarr types a group's members as arrays or groups alike: the schema says data[key] and
    # meta[key] are arrays, and the subclasses' groups (clouds) hold arrays.
    root: Any
    data: Any
    meta: Any

    def __init__(self, path: str | Path, require_finished: bool = True):
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            raise StoreError(f"{self.path}: not a store (no zarr.json); run the stage that writes it first")
        if require_finished and not (self.path / "_stage.json").is_file():
            raise StoreError(f"{self.path}: the store is unfinished (no _stage.json); re-run its stage")
        # Every recorded file present with its size (one stat each): a lost or truncated chunk is
        # an error naming the array, never fill values.  ``files``: the manifest (None: none).
        self.files = check_files(self.path, required=require_finished)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.root = zarr.open_group(str(self.path), mode="r", use_consolidated=True)
        except Exception as e:  # noqa: BLE001 - zarr raises several kinds here
            raise StoreError(f"{self.path}: cannot open the store: {e}") from None
        self.attrs: dict[str, Any] = dict(self.root.attrs)
        schema = self.attrs.get("schema")
        if self.SCHEMA is not None and schema != self.SCHEMA:
            raise StoreError(f"{self.path}: store schema is {schema!r}, expected {self.SCHEMA!r}")
        self.data = self.root["data"]
        self.meta = self.root["meta"]
        self.episode_ends = np.asarray(self.meta["episode_ends"][:], dtype=np.int64)
        self._frame_readers: dict[str, tuple] = {}  # read_frames: name -> (array, ShardFileReader or None)

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    def episode_bounds(self, e: int) -> tuple[int, int]:
        start = int(self.episode_ends[e - 1]) if e > 0 else 0
        return start, int(self.episode_ends[e])

    def episode_of(self, frames: np.ndarray) -> np.ndarray:
        """Episode index of each global frame index."""
        return np.searchsorted(self.episode_ends, np.asarray(frames), side="right")

    def stage_report(self) -> dict:
        return json.loads((self.path / "_stage.json").read_text())

    def read_frames(self, name: str, a: int, b: int) -> np.ndarray:
        """``data[name][a:b]`` of a per-frame array (images, depth), as a numpy array: through
        :class:`ShardFileReader` for the layout StoreWriter writes per-frame arrays in (its damage
        checks: a StoreError naming the store, the array and the chunk file, as zarr's reads are,
        ``zarr_decode``), through zarr for any other."""
        a, b = int(a), int(b)
        readers = self._frame_readers
        if name not in readers:  # zarr's metadata lookups are async round trips too: once per array
            arr = self.data[name]
            readers[name] = (arr, ShardFileReader.for_array(self.path, f"data/{name}", arr, self.files))
        arr, reader = readers[name]
        if reader is None or not (0 <= a <= b <= arr.shape[0]):
            return np.asarray(arr[a:b])
        return reader.read(a, b)


def shard_layout(arr: zarr.Array, folder: Path):
    """(rows per shard, rows per inner chunk, on-disk dtype, chunk key separator, blosc configuration
    or None) when ``arr`` (stored at ``folder``) has a layout StoreWriter writes with shards (a
    ``sharding_indexed`` codec over the first axis, ``bytes`` then optionally ``blosc``, the index at
    the end with its crc32c, a local folder); None for any other."""
    try:
        meta: Any = arr.metadata.to_dict()  # zarr.json's mapping (JSON values, read by key below)
        (codec,) = meta["codecs"]
        cfg = codec["configuration"]
        inner = tuple(cfg["chunk_shape"])
        outer = tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
        codecs = cfg["codecs"]
        names = [c["name"] for c in codecs]
        enc = meta["chunk_key_encoding"]
        ok = (codec["name"] == "sharding_indexed" and len(arr.shape) >= 1
              and inner[1:] == tuple(arr.shape[1:]) and outer[1:] == inner[1:] and outer[0] % inner[0] == 0
              and cfg.get("index_location", "end") == "end"
              and names in (["bytes"], ["bytes", "blosc"])
              and [c["name"] for c in cfg["index_codecs"]] == ["bytes", "crc32c"]
              and enc["name"] == "default" and Path(folder).is_dir())
        if not ok:
            return None
        dtype = np.dtype(arr.dtype)
        if dtype.itemsize > 1:
            endian = (codecs[0].get("configuration") or {}).get("endian", "little")
            dtype = dtype.newbyteorder("<" if endian == "little" else ">")
        blosc = dict(codecs[-1].get("configuration") or {}) if names[-1] == "blosc" else None
        return outer[0], inner[0], dtype, enc.get("configuration", {}).get("separator", "/"), blosc
    except Exception:  # noqa: BLE001 - any surprise in the metadata: zarr reads and writes
        return None


class EpisodeStore(ReplayStore):
    """An ingested dataset (``exaug.episodes/1``); see stages/ingest.py for its keys."""

    SCHEMA = EPISODES_SCHEMA

    def rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of global frame ``i`` at the working size."""
        return np.asarray(self.data["rgb"][int(i)])

    def frames(self, a: int, b: int) -> np.ndarray:
        """(b - a, H, W, 3) uint8 RGB of global frames [a, b) (e.g. one episode's bounds)."""
        return np.asarray(self.data["rgb"][int(a):int(b)])

    @property
    def has_depth_true(self) -> bool:
        return "depth_true" in self.data

    def depth_true(self, i: int) -> np.ndarray:
        """(H, W) float32 true z-depth [m] of frame ``i`` (NaN: no depth); synthetic datasets only."""
        if not self.has_depth_true:
            raise StoreError(f"{self.path}: no data/depth_true (only synthetic datasets with _truth have it)")
        return np.asarray(self.data["depth_true"][int(i)], dtype=np.float32)

    def camera_manifest(self, episode: int | None = None) -> dict:
        """The source camera's manifest dict at the working size, with its mount on the robot.

        The one place that says which camera an episode was recorded with.  Sources with
        different intrinsics (KITTI sequences 00-02 vs 04-10) give one camera per episode
        (``attrs["camera_per_episode"]`` true, each ``attrs["episodes"][e]["camera"]``): then
        pass ``episode``; without it this raises rather than hand back the wrong intrinsics.
        """
        if self.attrs.get("camera_per_episode"):
            if episode is None:
                raise StoreError(f"{self.path}: episodes have different cameras; ask for camera(episode=e)")
            cam = (self.attrs.get("episodes") or [{}])[int(episode)].get("camera")
            if not cam:
                raise StoreError(f"{self.path}: attrs.episodes[{episode}] has no camera, though "
                                 "camera_per_episode is set")
            return cam
        if not self.attrs.get("camera"):
            raise StoreError(f"{self.path}: no camera attribute")
        return self.attrs["camera"]

    def camera(self, episode: int | None = None):
        """:meth:`camera_manifest` as a ``Camera``."""
        from exaug.pipeline.cameras import Camera  # lazy: loads torch

        return Camera.from_manifest(self.camera_manifest(episode))


class DepthStore(ReplayStore):
    """Per-frame z-depth (``exaug.depth/1``), aligned frame by frame with an episode store."""

    SCHEMA = DEPTH_SCHEMA

    def backprojection_camera(self, episodes: EpisodeStore, episode: int):
        """The ``Camera`` that back-projects ``episode``'s depth, at the depth images' size.

        A depth estimator that calibrates its own camera (depth-train's learned lens) records it
        in this store's ``camera`` attribute, which then wins; otherwise the episode's own
        source camera (one per episode where the source has several calibrations)."""
        from exaug.pipeline.cameras import Camera  # lazy: loads torch

        cam = self.attrs.get("camera")
        if not cam or (episodes.attrs.get("camera_per_episode") and cam == episodes.attrs.get("camera")):
            cam = episodes.camera_manifest(episode if episodes.attrs.get("camera_per_episode") else None)
        c = Camera.from_manifest(cam)
        h, w = self.data["depth"].shape[1:]
        return c if (c.width, c.height) == (w, h) else c.resize(w, h)


class CloudStore(ReplayStore):
    """J_geo clouds of a depth store (``exaug.clouds/1``), aligned frame by frame with its episodes."""

    SCHEMA = CLOUDS_SCHEMA

    def __init__(self, path, require_finished: bool = True):
        super().__init__(path, require_finished)
        self.clouds = self.root["clouds"]
        self.offsets = np.asarray(self.root[CLOUD_OFFSETS][:], dtype=np.int64)

    def cloud(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s cloud: points (P_i, 3) float32 robot frame [m], weights (P_i,) float32 [m^2]."""
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        return np.asarray(self.root[CLOUD_POINTS][a:b]), np.asarray(self.root[CLOUD_WEIGHTS][a:b])


class ShardStore(ReplayStore):
    """Target-camera training shards (``exaug.shard/1``): the trainer's only input.

    Written by ``exaug.stages.render.RenderStage``.  Layout (N frames, E episodes,
    P cloud points in all)::

        data/image        (N, h, w, 3) uint8  synthetic target-camera view (a dual
                                              fisheye target: both lenses side by side)
        data/valid        (N, h, w)    bool   pixels that received colour
        data/time         (N,) float64 s
        data/pose         (N, 3) float64      [x, y, yaw] odometry frame, m / rad
        data/vel          (N, 2) float64      measured [v, w], m/s, rad/s
        data/cmd          (N, 2) float64      commanded [v, w] (NaN unknown)
        data/collision    (N,) bool
        data/source_frame (N,) int64          frame index in its source file
        data/episode      (N,) int64          episode index of each frame
        meta/episode_ends (E,) int64
        clouds/points     (P, 3) float32      robot frame of the frame's own pose, m:
                                              source-frame points in the collision
                                              height band, within the cloud radius
        clouds/weights    (P,) float32        the appendix's area weights w^g, m^2
        clouds/offsets    (N+1,) int64        frame i's points: [offsets[i], offsets[i+1])

    Optional, with the ``offpath`` attribute {lateral, yaw, seed[, approach, approach_gap,
    approach_cone, approach_reach]} (the render stage's off-path views, beyond the paper)::

        data/offpath_image (N, h, w, 3) uint8 the view of a robot offset from the recorded pose
        data/offpath_valid (N, h, w)    bool
        data/offpath      (N, 3) float64      that offset [dx m, dy m, dyaw rad] in the recorded robot
                                              frame (dx = 0 but for approach views)

    Image-like arrays have one-frame chunks inside zarr shards of ``block_frames``
    frames (256), each written whole by one writer; the ragged cloud arrays have
    chunks of 16384 points.

    Attributes: schema, camera (target manifest dict), camera_name, dataset,
    format, rate (Hz), robot (manifest dict), pair_window, source_camera,
    depth_estimator, depth_metric, depth_scale, scale_source, height_band
    [lo, hi] (m), cloud_radius (m), cloud_reach (what the radius covers:
    pair_window, v_max, rate, max_robot_radius; schemas.jgeo_reach), method (paper | nearest), truth (the
    synthetic ``_truth`` folder relative to the shard's parent, or null),
    episodes (copied from the episode store), inputs (input stores relative to
    the shard's parent), fingerprint, fingerprints, provenance.
    """

    SCHEMA = SHARD_SCHEMA

    def __init__(self, path: str | Path, require_finished: bool = True):
        super().__init__(path, require_finished)
        if "clouds" not in self.root:
            raise StoreError(f"{self.path}: no clouds group: not a complete {SHARD_SCHEMA} store")
        self.clouds = self.root["clouds"]
        self.cloud_offsets = np.asarray(self.clouds["offsets"][:], dtype=np.int64)
        if len(self.cloud_offsets) != self.n_frames + 1:
            raise StoreError(f"{self.path}: clouds/offsets has {len(self.cloud_offsets)} entries, "
                             f"expected frames + 1 = {self.n_frames + 1}")

    def image(self, i: int) -> np.ndarray:
        """(h, w, 3) uint8 target view of frame ``i``."""
        return np.asarray(self.data["image"][int(i)])

    def valid(self, i: int) -> np.ndarray:
        """(h, w) bool: the pixels of frame ``i`` that received colour."""
        return np.asarray(self.data["valid"][int(i)])

    def cloud(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s J_geo cloud: points (P_i, 3) float32 robot frame [m], weights (P_i,) float32."""
        a, b = int(self.cloud_offsets[i]), int(self.cloud_offsets[i + 1])
        return np.asarray(self.clouds["points"][a:b]), np.asarray(self.clouds["weights"][a:b])
