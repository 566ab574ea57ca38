"""The pieces of each export format that the export stage (stages/export.py) assembles.

Each format is the layout its client reads with its own code and configuration:

* GNM / ViNT / NoMaD (visualnav-transformer's ``ViNT_Dataset`` after its ``data_split.py``):
  trajectory folders named after the source trajectory, the spacing keyed by dataset name,
  and an optional centred 4:3 crop or pad (:func:`fit_aspect`) so that ViNT's own 4:3 centre
  crop (``resize_and_aspect_crop``) is a no-op.
* webdataset with a batched loader (``.batched(n)`` or a DataLoader's default collate): every
  per-frame field a fixed-shape ``.npy`` (:func:`wds_sample`).
* diffusion_policy's ``ReplayBuffer`` (zarr 2 API): the shard layout in Zarr format 2 with
  multi-frame Blosc chunks (:func:`zarr2_compressor`, :func:`zarr2_chunk_frames`).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
import tarfile
from pathlib import PurePosixPath

import cv2
import numpy as np

from exaug.pipeline.manifests import ManifestError

# ---------------------------------------------------------------------------- GNM / ViNT

#: Where ViNT's data_split.py writes its splits by default (relative to visualnav-transformer/train).
VINT_SPLITS_DIR = "vint_train/data/data_splits"


def parse_aspect(text: str, option: str) -> tuple[int, int]:
    """``"4:3"`` -> (4, 3); anything else is a usage error naming the option."""
    m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) <= 0 or int(m.group(2)) <= 0:
        raise ManifestError("exaug export", option, f"expected W:H with positive integers (4:3), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def fit_aspect(w: int, h: int, aspect: tuple[int, int], mode: str) -> tuple[int, int, int, int]:
    """The centred window (x0, y0, width, height) of a ``w`` x ``h`` image at ``aspect``.

    ``crop``: the largest centred window of that aspect inside the image, rounded the way
    torchvision's ``center_crop`` (which ViNT calls) rounds: width ``int(h * a)`` or height
    ``int(w / a)``, offset ``int(round(excess / 2))``.  ``pad``: the smallest centred canvas
    of that aspect holding the whole image (x0, y0 <= 0: the image sits at (-x0, -y0)); ViNT's
    crop of it keeps every source pixel.
    """
    a = aspect[0] / aspect[1]
    if mode == "crop":
        if w / h > a:
            cw, ch = int(h * a), h
        else:
            cw, ch = w, int(w / a)
    elif mode == "pad":
        # ViNT keeps int(h' * a) columns of a wide canvas and int(w' / a) rows of a tall one:
        # both canvases below keep at least the whole image.
        cw, ch = (w, int(math.ceil(w / a))) if w / h > a else (int(h * a), h)
    else:
        raise ValueError(mode)
    return int(round((w - cw) / 2.0)), int(round((h - ch) / 2.0)), cw, ch


def apply_window(img: np.ndarray, window: tuple[int, int, int, int]) -> np.ndarray:
    """``img`` (H, W[, C]) cut or zero-padded to ``window`` (see :func:`fit_aspect`)."""
    x0, y0, cw, ch = window
    h, w = img.shape[:2]
    out = np.zeros((ch, cw) + img.shape[2:], img.dtype)
    sx0, sy0 = max(x0, 0), max(y0, 0)
    sx1, sy1 = min(x0 + cw, w), min(y0 + ch, h)
    out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def vint_crop_window(w: int, h: int) -> tuple[int, int, int, int]:
    """What ViNT's ``resize_and_aspect_crop`` keeps of a ``w`` x ``h`` image: (x0, y0, w, h).

    It centre-crops to (h, int(h * 4/3)) when the image is wider than tall, otherwise to
    (int(w / (4/3)), w) (``vint_train/data/data_utils.py``), before resizing to image_size."""
    a = 4 / 3
    cw, ch = (int(h * a), h) if w > h else (w, int(w / a))
    return int(round((w - cw) / 2.0)), int(round((h - ch) / 2.0)), cw, ch


#: File suffixes a trajectory name drops (RECON's .hdf5 files, bags).
SOURCE_SUFFIXES = (".hdf5", ".h5", ".bag", ".zarr", ".pkl")


def trajectory_names(attrs: dict, n_episodes: int, dataset: str, camera: str) -> list[str]:
    """One GNM trajectory folder name per episode, after its source trajectory.

    ``<source>_<k>``: the episode's source file or folder name (``attrs["episodes"][e]["source"]``,
    its suffix dropped; its whole relative path, ``/`` as ``_``, where two sources share a
    name) and ``k``, the episode's index among those cut from that source (cleaning may split
    one recording into several).  A shard without episode
    records gets ``<dataset>_<camera>_e<episode:05d>``."""
    eps = attrs.get("episodes") or []
    if len(eps) != n_episodes or not all(isinstance(e, dict) and e.get("source") for e in eps):
        return [f"{dataset}_{camera}_e{e:05d}" for e in range(n_episodes)]
    # the source's own name (its folder or file stem: RECON's jackal_..., a GNM trajectory),
    # or its whole relative path where two sources share a stem
    paths = [PurePosixPath(str(ep["source"])) for ep in eps]
    stems = {p: (p.stem if p.suffix.lower() in SOURCE_SUFFIXES else p.name) for p in paths}
    full = len({stems[p] for p in set(paths)}) < len(set(paths))
    names, seen = [], {}
    for p in paths:
        stem = str(p.with_suffix("") if p.suffix.lower() in SOURCE_SUFFIXES else p) if full else stems[p]
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("_.") or "trajectory"
        k = seen.get(stem, 0)
        seen[stem] = k + 1
        names.append(f"{stem}_{k}")
    return names


def vint_blocks(name: str, spacing: float, out_abs: str) -> tuple[str, str]:
    """The two YAML blocks a ViNT/NoMaD user pastes: (data_config entry, train config entry).

    The first goes into ``train/vint_train/data/data_config.yaml`` (ViNT reads the spacing
    from there by dataset name); the second under ``datasets:`` of ``config/vint.yaml``,
    ``nomad.yaml`` or ``gnm.yaml``, with the split folders that ``data_split.py`` writes by
    default (relative to ``train/``, where ViNT's train.py runs)."""
    data_cfg = f"{name}:\n  metric_waypoint_spacing: {spacing:.4f} # measured from the exported poses, m\n"
    train_cfg = (
        f"  {name}:\n"
        f"    data_folder: {out_abs}\n"
        f"    train: {VINT_SPLITS_DIR}/{name}/train/\n"
        f"    test: {VINT_SPLITS_DIR}/{name}/test/\n"
        f"    end_slack: 0\n"
        f"    goals_per_obs: 1\n"
        f"    negative_mining: True\n"
    )
    return data_cfg, train_cfg


def encode_jpeg(img: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    assert ok
    return buf.tobytes()


# ---------------------------------------------------------------------------- webdataset

#: Default frames per tar: enough tars that every DataLoader worker (webdataset splits by
#: tar) gets data, at most this many frames in one.
WDS_MAX_FRAMES_PER_TAR = 1000
WDS_MIN_TARS = 8


def default_frames_per_tar(n_frames: int) -> int:
    """``min(1000, ceil(N / 8))``: a shard of 8+ frames makes 8+ tars, so up to 8 workers get data."""
    return max(1, min(WDS_MAX_FRAMES_PER_TAR, math.ceil(n_frames / WDS_MIN_TARS)))


def npy_bytes(arr: np.ndarray) -> bytes:
    bio = io.BytesIO()
    np.save(bio, np.asarray(arr), allow_pickle=False)
    return bio.getvalue()


def encode_png(img: np.ndarray) -> bytes:
    bgr = img[..., ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(bgr))
    assert ok
    return buf.tobytes()


class TarSink:
    """Writes samples as webdataset reads them: member ``<key>.<field>``, a sample's members
    together (fields sorted), mtime 0 and fixed owner so the same shard gives the same bytes.
    (webdataset's own TarWriter does the same but imports torch, 4 s in every worker.)"""

    def __init__(self, fileobj, path=None):
        self.tar = tarfile.open(fileobj=fileobj, mode="w|")
        self.path = path  # named on a failed write (tarfile's stream names no file)

    def write(self, sample: dict) -> None:
        key = sample["__key__"]
        for field in sorted(k for k in sample if not k.startswith("_")):
            data = sample[field]
            ti = tarfile.TarInfo(f"{key}.{field}")
            ti.size, ti.mtime, ti.mode, ti.uname, ti.gname = len(data), 0, 0o444, "exaug", "exaug"
            with self._named():
                self.tar.addfile(ti, io.BytesIO(data))

    def close(self) -> None:
        with self._named():
            self.tar.close()

    @contextlib.contextmanager
    def _named(self):
        try:
            yield
        except OSError as e:
            if e.filename is not None or self.path is None:
                raise
            raise OSError(e.errno, e.strerror or str(e), str(self.path)) from None

    def abandon(self) -> None:
        """Drop the stream without writing its end: after a failed write (a full disk) closing would
        write again, and the stream's finaliser would print a traceback at exit."""
        self.tar.closed = True
        self.tar.fileobj.closed = True

    def __enter__(self) -> "TarSink":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abandon()


def decode_png(key: str, data: bytes):
    """A webdataset decoder handler for the exported ``.png``: (h, w, 3) uint8 RGB, through OpenCV.

    ``wds.WebDataset(urls).decode(decode_png)``: the same arrays as ``.decode("rgb8")``, which
    needs Pillow (torchvision brings it; exaug does not depend on it).  Other members fall
    through to webdataset's own handlers (.npy, .json)."""
    if not key.lower().endswith(".png"):
        return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(img[..., ::-1])


def padded_cloud(pts: np.ndarray, w: np.ndarray, size: int) -> tuple[np.ndarray, int]:
    """A frame's J_geo cloud as a fixed (size, 4) float32 [x, y, z, w^g] and its point count.

    Rows past the count are zeros, weight 0 included, so a weighted sum over all rows is the
    sum over the real points.  A cloud with more than ``size`` points keeps ``size`` of them
    evenly spaced in storage order, their weights scaled by P_i / size so the total area is kept."""
    n = len(pts)
    out = np.zeros((size, 4), np.float32)
    if n > size:
        idx = (np.arange(size, dtype=np.int64) * n) // size
        pts, w = pts[idx], w[idx] * np.float32(n / size)
        n = size
    out[:n, :3] = pts
    out[:n, 3] = w
    return out, n


def wds_key(dataset: str, camera: str, episode: int, frame: int) -> str:
    """``<dataset>_<camera>_e<episode:05d>_f<frame:06d>``, dots replaced: webdataset splits a
    member name at its first dot."""
    return f"{dataset}_{camera}_e{episode:05d}_f{frame:06d}".replace(".", "-")


def wds_sample(key: str, image: np.ndarray, valid: np.ndarray, series: dict[str, np.ndarray],
               cloud: np.ndarray, cloud_n: int, ident: dict) -> dict:
    """One webdataset sample (member extension -> bytes).  Every field has one shape for the
    whole export, so webdataset's ``.batched(n)`` and torch's default collate stack them."""
    s = {"__key__": key, "png": encode_png(image), "valid.npy": npy_bytes(np.asarray(valid, bool))}
    for name, v in series.items():
        s[f"{name}.npy"] = npy_bytes(v)
    s["cloud.npy"] = npy_bytes(cloud)
    s["cloud_n.npy"] = npy_bytes(np.int64(cloud_n))
    s["json"] = json.dumps(ident, sort_keys=True).encode()
    return s


# ---------------------------------------------------------------------------- zarr format 2

#: Bytes of one chunk of a per-frame array (diffusion_policy's own default target is 2e6).
ZARR2_CHUNK_BYTES = 2_000_000
#: Rows per chunk of the per-frame series and of the ragged cloud arrays.
ZARR2_SERIES_CHUNK = 65536


def zarr2_chunk_frames(frame_bytes: int, n_frames: int) -> int:
    """Frames per chunk of an image-like array: about 2 MB a chunk, at least one frame."""
    return max(1, min(max(n_frames, 1), ZARR2_CHUNK_BYTES // max(frame_bytes, 1)))


def zarr2_compressor(dtype):
    """Blosc-zstd, as the v3 shards: bytes level 1 without shuffling, wider types level 3 shuffled."""
    import numcodecs  # lazy: loads numcodecs

    if np.dtype(dtype).itemsize == 1:
        return numcodecs.Blosc(cname="zstd", clevel=1, shuffle=numcodecs.Blosc.NOSHUFFLE)
    return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)


def zarr2_array(group, name: str, shape: tuple, dtype, chunk_rows: int):
    """Create a format-2 array chunked along the first axis only (what ReplayBuffer expects)."""
    shape = tuple(int(s) for s in shape)
    chunks = (max(1, min(chunk_rows, shape[0] or 1)),) + shape[1:]
    fill = np.nan if np.dtype(dtype).kind == "f" else 0
    return group.create_array(name, shape=shape, dtype=dtype, chunks=chunks, compressors=zarr2_compressor(dtype),
                              fill_value=fill, config={"write_empty_chunks": True})
