"""What every ingest reader shares: the source record, image decoding, planar motion, cleaning.

A reader module (``ingest_kitti``, ``ingest_recon``, ``ingest_gs``, ``ingest_gnm``) knows one
native layout.  It offers three functions:

* ``list_sources(src: Path, options: dict) -> list[SourceRef]``: the sources, one per source
  file / trajectory folder / sequence, in a stable order;
* ``count_frames(src: Path, ref: SourceRef, config: dict) -> int | None``: the frames of one
  source, counted without reading them (None: unknown), so that a long source is split into
  frame-range partitions;
* ``open_source(src: Path, ref: SourceRef, config: dict) -> Source``: everything about one
  source except the decoded pixels, validated (``config["frames"]`` = [a, b): the range whose
  frames ``encoded`` must serve; readers may read only those).  Problems that make the whole source
  unusable raise :class:`InputError` (with ``frames`` = what it costs); problems of single frames are
  listed in ``Source.issues`` so the stage can fail on the first one or drop the frame.

The stage (``ingest.py``) decodes the frames, converts them to the working size through the
camera library and cleans the episodes with :func:`clean_episodes`.
"""

from __future__ import annotations

import math
import os
import stat
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.pipeline.manifests import MAX_CAMERA_PIXELS
from exaug.pipeline.planar import wrap_angle

JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"


#: Larger than any frame file of a supported dataset (an 8K PNG is about 100 MB): a bigger one is
#: refused before it is read, so a link to a huge file cannot exhaust memory.
MAX_FRAME_FILE_BYTES = 512 << 20


def read_frame_file(path: Path, what: str, frame: int | None) -> bytes:
    """The bytes of one frame's image file, or :class:`InputError` naming it and the frame
    (:func:`read_source_file`).  ``what`` is what was expected, e.g. ``"a readable JPEG file"``."""
    return read_source_file(path, what, frame=frame)


def _opened_regular(path: Path, what: str, frame: int | None, frames: int, limit: int):
    """``path`` opened without blocking, checked to be a regular file (following links) of at most
    ``limit`` bytes: (file object, size), or :class:`InputError` naming it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        raise InputError(path, f"{what}: {e.strerror or e}", frame=frame, frames=frames) from None
    fh = os.fdopen(fd, "rb")
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        fh.close()
        kind = "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or \
            stat.S_ISBLK(st.st_mode) else "a folder" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise InputError(path, f"{what} (a regular file), got {kind}", frame=frame, frames=frames)
    if st.st_size > limit:
        fh.close()
        raise InputError(path, f"{what} of at most {limit >> 20} MB, got {st.st_size} bytes", frame=frame,
                         frames=frames)
    return fh, st.st_size


def read_source_file(path: Path, what: str, frame: int | None = None, frames: int = 1,
                     limit: int = MAX_FRAME_FILE_BYTES) -> bytes:
    """The bytes of a source file (a frame's image, a trajectory pickle, a text list), or
    :class:`InputError` naming it (and the frame) with what was expected.

    Opened without blocking and checked before it is read: it must be a regular file (a FIFO
    would hang the read, ``/dev/zero`` would never end) of at most ``limit`` bytes.  ``frames``:
    the frames the problem costs when skipped."""
    fh, _ = _opened_regular(path, what, frame, frames, limit)
    with fh:
        try:
            return fh.read(limit + 1)
        except OSError as e:
            raise InputError(path, f"{what}: {e.strerror or e}", frame=frame, frames=frames) from None


def check_regular_file(path: Path, what: str, frames: int = 1, limit: int = 1 << 40) -> int:
    """The size of ``path`` when it is a regular file (following links) of at most ``limit`` bytes,
    else :class:`InputError`: for files a library opens itself (h5py), which would block on a FIFO."""
    fh, size = _opened_regular(path, what, None, frames, limit)
    fh.close()
    return size


def allocated_memmap(path: Path, dtype, shape: tuple) -> np.ndarray:
    """``np.lib.format.open_memmap(path, "w+", dtype, shape)`` with its blocks allocated up front.

    A memory map over a sparse file on a full disk does not fail on a write: the kernel kills the
    process with SIGBUS ("Bus error") when a page cannot be stored.  ``posix_fallocate`` reserves
    every block first, so a full disk is an OSError (ENOSPC) naming ``path``, reported in one
    line like any other write."""
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    try:
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
        finally:
            os.close(fd)
    except OSError as e:
        del arr
        raise OSError(e.errno, e.strerror, str(path)) from None
    return arr


def is_hidden(name: str) -> bool:
    """Names starting with ``_`` or ``.`` are ours (``_truth``) or the OS's, never source data."""
    return name.startswith(("_", "."))


@dataclass(frozen=True)
class SourceRef:
    """One partition: ``key`` (a folder-safe partition key), ``rel`` (the source's path relative
    to the dataset root, as written in the store and in ``_truth/truth.json``) and the split
    (``train`` / ``test``) when the dataset declares one."""

    key: str
    rel: str
    split: str | None = None


@dataclass(frozen=True)
class FrameIssue:
    """A problem of one frame's metadata: the frame is unusable (dropped under ``--on-error skip``)."""

    file: str
    frame: int
    reason: str


@dataclass
class Source:
    """One source (RECON file, GNM trajectory, KITTI sequence) before its pixels are decoded.

    Shapes (n = frames in the source, indexed by the source's own frame index):

    * ``time`` (n,) float64 s from the start of the source; NaN where unknown.
    * ``pose`` (n, 3) float64 [x m, y m, yaw rad], planar, in the source's odometry frame,
      x forward, y left, yaw counter-clockwise.
    * ``vel`` (n, 2) float64 measured [v m/s, w rad/s], or None: then the stage derives it by
      finite differences of the poses over the times, inside each clean episode.
    * ``cmd`` (n, 2) float64 commanded [v, w]; NaN where the dataset does not say.
    * ``collision`` (n,) bool.
    * ``camera``: the native camera of the images (validated manifest dict, native resolution).
    * ``image_file(k)`` names frame k's image for messages; ``encoded(k)`` returns its bytes and
      may raise :class:`InputError` for that frame (unreadable file).
    """

    rel: str
    n: int
    time: np.ndarray
    pose: np.ndarray
    cmd: np.ndarray
    collision: np.ndarray
    camera: dict
    codec: str  # "jpeg" | "png": what encoded() returns
    encoded: Callable[[int], bytes]
    image_file: Callable[[int], str]
    vel: np.ndarray | None = None
    issues: list[FrameIssue] = field(default_factory=list)
    image_kind: str | None = None  # gs: "raw_dual" | "cropped"
    #: Geometric steps from the stored image to the upright lens image, applied to the pixels and
    #: (through the camera library) to ``camera`` alike: ("lens", "front"|"rear"),
    #: ("crop", x0, y0, w, h), ("rotate90", k clockwise quarter turns), ("side_by_side", steps_a,
    #: steps_b): two lens images of one dual-fisheye frame, each from its own steps, side by side
    #: (the camera stays a dual fisheye).  The stage adds the resize (to each side's image).
    image_ops: list = field(default_factory=list)
    #: Steps applied to ``camera`` only, before ``image_ops``: they make the camera of the stored
    #: images from the manifest's camera (GS cropped images from the raw dual-fisheye camera).
    camera_ops: list = field(default_factory=list)
    #: (W, H) of the stored images; None: the camera's size.
    image_size: tuple[int, int] | None = None
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------
# Image decoding


def check_encoded(data: bytes, codec: str, file: str, frame: int | None) -> None:
    """Refuse bytes that are not one complete JPEG/PNG.

    cv2.imdecode happily returns a half-grey image for a truncated JPEG (it only warns), so
    truncation is detected from the container: a JPEG must start with SOI and end with EOI, a
    PNG must start with its signature and end with the IEND chunk.
    """
    if len(data) == 0:
        raise InputError(file, f"an encoded {codec.upper()} image, got 0 bytes", frame=frame)
    if codec == "jpeg":
        if not data.startswith(JPEG_SOI):
            raise InputError(file, "a JPEG image (bytes starting with FF D8), got something else", frame=frame)
        if not data.endswith(JPEG_EOI):
            raise InputError(file, "a complete JPEG image ending with the EOI marker FF D9; it is truncated "
                             "or has trailing garbage", frame=frame)
    elif codec == "png":
        if not data.startswith(PNG_SIGNATURE):
            raise InputError(file, "a PNG image (the 8-byte PNG signature), got something else", frame=frame)
        if not data.endswith(PNG_IEND):
            raise InputError(file, "a complete PNG image ending with the IEND chunk; it is truncated",
                             frame=frame)
    else:  # pragma: no cover - reader bug
        raise AssertionError(codec)


#: libjpeg's warnings that mean the pixels are not what was encoded (libjpeg-turbo's JWRN_*
#: texts): it substitutes grey or garbage for the damaged part and carries on.  Other decoder
#: output (an unknown JFIF revision, libpng's notes) is passed on to stderr unchanged.
DECODER_DAMAGE = ("Corrupt JPEG data", "Premature end of JPEG file", "Invalid SOS parameters",
                  "Inconsistent progression sequence", "Huffman table", "libpng error")

_capture_lock = threading.Lock()
_capture: dict = {}  # pid -> fd of an in-memory file that receives fd 2 during a decode


def _capture_fd() -> int:
    fd = _capture.get(os.getpid())
    if fd is None:  # once per process (a forked worker makes its own)
        try:
            fd = os.memfd_create("exaug-decoder-messages", os.MFD_CLOEXEC)
        except (AttributeError, OSError):
            f = tempfile.TemporaryFile()
            fd = os.dup(f.fileno())
            f.close()
        _capture[os.getpid()] = fd
    return fd


def imdecode_messages(data: bytes, flags: int) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` and what the decoder wrote to stderr meanwhile.

    OpenCV's JPEG decoder reports libjpeg warnings (a damaged entropy-coded segment: "Corrupt
    JPEG data: ...") only by printing them to the process's stderr, and returns a patched-up
    image.  So fd 2 points at an in-memory file for the duration of the call (a lock keeps
    threads of this process from interleaving; output of other threads written meanwhile is
    passed on, after the call).  Costs a handful of syscalls, some µs, per image.
    """
    import cv2  # lazy: loads cv2

    buf = np.frombuffer(data, np.uint8)
    with _capture_lock:
        try:
            fd = _capture_fd()
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)  # fd 2 will share this offset: write from the start
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError):  # no usable fd 2 (closed): decode without listening
            return cv2.imdecode(buf, flags), ""
        os.dup2(fd, 2)
        try:
            img = cv2.imdecode(buf, flags)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        n = os.fstat(fd).st_size
        text = os.pread(fd, n, 0).decode("utf-8", "replace") if n else ""
    return img, text


def decode_rgb(data: bytes, codec: str, file: str, frame: int | None,
               size: tuple[int, int] | None = None) -> np.ndarray:
    """Decode one JPEG/PNG to an (H, W, 3) uint8 RGB array; ``size`` = expected (W, H) or None.

    Strict: a header declaring a size other than ``size``, or more than
    :data:`MAX_IMAGE_PIXELS`, is an InputError for the frame before anything is decoded; so is a
    decoder warning that the data is damaged (see :data:`DECODER_DAMAGE`), and a decoded size
    other than ``size``.
    """
    import cv2  # lazy: loads cv2

    check_encoded(data, codec, file, frame)
    check_header(data, codec, file, frame, size)
    img, messages = imdecode_messages(data, cv2.IMREAD_COLOR)
    damage = [ln.strip() for ln in messages.splitlines() if any(d in ln for d in DECODER_DAMAGE)]
    other = [ln for ln in messages.splitlines() if ln.strip() and ln.strip() not in damage]
    if other:
        sys.stderr.write("\n".join(other) + "\n")
    if damage:
        raise InputError(file, f"an intact {codec.upper()} image; the decoder reports damaged data: "
                         f"{'; '.join(dict.fromkeys(damage))}", frame=frame)
    if img is None:
        raise InputError(file, f"a decodable {codec.upper()} image; the decoder rejected it (corrupt data)",
                         frame=frame)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise InputError(file, f"an image of {size[0]}x{size[1]} px (the source camera's size), got "
                         f"{img.shape[1]}x{img.shape[0]}", frame=frame)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


#: The largest image ingest decodes: the largest camera a manifest may describe, 2^26 pixels
#: (8192 x 8192; 192 MiB as RGB).  A header that claims more is refused before the decoder
#: allocates for it (a 30000^2 JPEG header would make it allocate 2.5 GB).
MAX_IMAGE_PIXELS = MAX_CAMERA_PIXELS

_JPEG_SOF = frozenset((0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF))


def header_size(data: bytes, codec: str) -> tuple[int, int] | None:
    """(W, H) that an encoded image's header declares (PNG IHDR, JPEG SOF), or None where the
    header cannot be found (the decoder then judges the bytes)."""
    if codec == "png":
        if data.startswith(PNG_SIGNATURE) and len(data) >= 24 and data[12:16] == b"IHDR":
            return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        return None
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # a fill byte before a marker
            i += 1
            continue
        if marker == 0xDA:  # start of scan before any frame header
            return None
        if marker in _JPEG_SOF:
            return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None


def check_header(data: bytes, codec: str, file: str, frame: int | None,
                 size: tuple[int, int] | None = None) -> tuple[int, int] | None:
    """The header's (W, H), refused before any pixel is decoded when it is not ``size`` (the
    expected (W, H)) or exceeds :data:`MAX_IMAGE_PIXELS`: memory stays bounded by the expected
    size whatever a header claims."""
    hs = header_size(data, codec)
    if hs is None:
        return None
    w, h = hs
    if size is not None and (w, h) != tuple(size):
        raise InputError(file, f"an image of {size[0]}x{size[1]} px (the source camera's size), got a "
                         f"{codec.upper()} header declaring {w}x{h}", frame=frame)
    if w * h > MAX_IMAGE_PIXELS or w == 0 or h == 0:
        raise InputError(file, f"an image of 1 to {MAX_IMAGE_PIXELS} pixels, got a {codec.upper()} header "
                         f"declaring {w}x{h}", frame=frame)
    return hs


def image_size(data: bytes, codec: str, file: str, frame: int | None) -> tuple[int, int]:
    """(W, H) of an encoded image without decoding its pixels (PNG IHDR / JPEG SOF), checked
    against :data:`MAX_IMAGE_PIXELS`; decoded only where the header cannot be found."""
    check_encoded(data, codec, file, frame)
    hs = check_header(data, codec, file, frame)
    if hs is not None:
        return hs
    img = decode_rgb(data, codec, file, frame)
    return img.shape[1], img.shape[0]


# ----------------------------------------------------------------------------
# Geometric steps: one list drives the camera (through the camera library, the only place
# intrinsics change), the pixels and the true depth alike.


def apply_camera_ops(cam, ops):
    """``cam`` (a ``Camera``) after the steps ``ops`` (see ``Source.image_ops``, plus ``("resize", w, h)``)."""
    for op in ops:
        if op[0] == "side_by_side":
            from exaug.pipeline.cameras import Camera  # lazy: loads torch

            cam = Camera.side_by_side(apply_camera_ops(cam, op[1]), apply_camera_ops(cam, op[2]))
        elif op[0] == "lens":
            cam = cam.lens(op[1])
        elif op[0] == "crop":
            cam = cam.crop(*op[1:])
        elif op[0] == "rotate90":
            cam = cam.rotate90(op[1])
        elif op[0] == "resize":
            cam = cam.resize(*op[1:])
        else:  # pragma: no cover - reader bug
            raise AssertionError(op)
    return cam


def apply_image_ops(img: np.ndarray, ops, nearest: bool = False) -> np.ndarray:
    """An (H, W, ...) image after ``ops``.  Colour is resized with area averaging (cv2 INTER_AREA);
    ``nearest`` (true depth) picks, for each output pixel centre, the source pixel whose centre is
    closest under the pixel-centres-at-integers convention (u_src = (u + 0.5) w / W - 0.5), which
    is the camera library's resize mapping, so depth and intrinsics stay aligned."""
    import cv2  # lazy: loads cv2

    for op in ops:
        if op[0] == "side_by_side":
            a, b = apply_image_ops(img, op[1], nearest), apply_image_ops(img, op[2], nearest)
            if a.shape[0] != b.shape[0]:
                raise ValueError(f"side_by_side: lens images of {a.shape[0]} and {b.shape[0]} rows")
            img = np.concatenate([a, b], axis=1)
            continue
        if op[0] == "lens":
            continue  # lens selection changes the camera only; pixels stay in full-image coordinates
        if op[0] == "crop":
            x0, y0, w, h = (int(v) for v in op[1:])
            if x0 < 0 or y0 < 0 or x0 + w > img.shape[1] or y0 + h > img.shape[0]:
                raise ValueError(f"crop {w}x{h}+{x0}+{y0} outside a {img.shape[1]}x{img.shape[0]} image")
            img = img[y0:y0 + h, x0:x0 + w]
        elif op[0] == "rotate90":
            img = np.ascontiguousarray(np.rot90(img, -int(op[1]) % 4))  # np.rot90 turns counter-clockwise
        elif op[0] == "resize":
            W, H = int(op[1]), int(op[2])
            if (img.shape[1], img.shape[0]) == (W, H):
                continue
            if nearest:
                us = np.clip(np.floor((np.arange(W) + 0.5) * img.shape[1] / W), 0, img.shape[1] - 1).astype(np.intp)
                vs = np.clip(np.floor((np.arange(H) + 0.5) * img.shape[0] / H), 0, img.shape[0] - 1).astype(np.intp)
                img = img[vs[:, None], us[None, :]]
            else:
                img = cv2.resize(np.ascontiguousarray(img), (W, H), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


def ops_output_size(size: tuple[int, int], ops) -> tuple[int, int]:
    """(W, H) of an image of ``size`` after ``ops``."""
    w, h = size
    for op in ops:
        if op[0] == "side_by_side":
            (wa, h), (wb, _hb) = ops_output_size((w, h), op[1]), ops_output_size((w, h), op[2])
            w = wa + wb
        elif op[0] == "crop":
            w, h = int(op[3]), int(op[4])
        elif op[0] == "rotate90" and int(op[1]) % 2:
            w, h = h, w
        elif op[0] == "resize":
            w, h = int(op[1]), int(op[2])
    return w, h


# ----------------------------------------------------------------------------
# KITTI calibration (read by the KITTI reader and by depth's velodyne truth)


def parse_calib(path: Path, frames: int, need: tuple[str, ...] = ("P2",),
                what: str = "the calibration file calib.txt (P0..P3, Tr)") -> dict[str, np.ndarray]:
    """``key: floats`` lines of a KITTI calib.txt -> flat float64 arrays (the one parser of it).

    Other lines are ignored (as common readers do).  Each key of ``need`` must be a line of 12
    finite numbers (a 3x4 matrix: P0..P3 projections, Tr velodyne -> cam0), else an InputError of
    the file costing ``frames``; a ``P*`` of them must also have an invertible intrinsic part
    (:func:`check_projection`).
    """
    out = {}
    for line in read_text_lines(path, what, frames):
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            vals = np.array([float(v) for v in rest.split()], np.float64)
        except ValueError:
            continue
        out[key.strip()] = vals
    for key in need:
        if key not in out or len(out[key]) != 12:
            got = "missing" if key not in out else f"{len(out[key])} values"
            raise InputError(path, f"a '{key}:' line with 12 values (a 3x4 matrix), {got}", frames=frames)
        if not np.isfinite(out[key]).all():
            raise InputError(path, f"finite numbers in '{key}:', got {out[key].tolist()}", frames=frames)
        if key.startswith("P"):
            check_projection(out[key], path, key, frames)
    return out


def check_projection(p: np.ndarray, path: Path, key: str, frames: int) -> None:
    """A rectified projection P = K [I | t]: K (its left 3x3) upper triangular with fx, fy > 0 and
    K[2, 2] = 1 up to scale, so K^-1 exists; a singular P makes every point project nowhere."""
    K = np.asarray(p, np.float64).reshape(3, 4)[:, :3]
    fx, fy, k22 = K[0, 0], K[1, 1], K[2, 2]
    cond = np.linalg.cond(K) if np.isfinite(K).all() else np.inf
    if not (fx > 0 and fy > 0 and k22 > 0 and cond < 1e12):
        raise InputError(path, f"'{key}:' a projection K [I | t] with an invertible K (fx, fy > 0, K[2,2] > 0); "
                         f"got K = {K.tolist()} (singular)", frames=frames)



# ----------------------------------------------------------------------------
# Planar motion


def step_motion(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step k -> k+1 (n-1 steps): forward and left displacement in frame k's heading [m]
    and the yaw change [rad, wrapped]."""
    d = np.diff(pose[:, :2], axis=0)
    c, s = np.cos(pose[:-1, 2]), np.sin(pose[:-1, 2])
    fwd = c * d[:, 0] + s * d[:, 1]
    left = -s * d[:, 0] + c * d[:, 1]
    dyaw = wrap_angle(np.diff(pose[:, 2]))
    return fwd, left, dyaw


def finite_difference_velocity(pose: np.ndarray, time: np.ndarray) -> np.ndarray:
    """(m, 2) [v, w] of one clean episode from its poses (m, 3) and times (m,).

    Forward differences: frame k's velocity is the motion over [t_k, t_k+1] expressed in frame
    k (v along its heading, signed); the last frame repeats the one before it.  A one-frame
    episode has zero velocity.
    """
    m = len(pose)
    out = np.zeros((m, 2), np.float64)
    if m < 2:
        return out
    fwd, _left, dyaw = step_motion(pose)
    dt = np.diff(time)
    out[:-1, 0] = fwd / dt
    out[:-1, 1] = dyaw / dt
    out[-1] = out[-2]
    return out


# ----------------------------------------------------------------------------
# Episode cleaning


@dataclass
class Cleaning:
    """Result of :func:`clean_episodes` for one source.

    ``episodes`` are (start, end) half-open ranges of source frame indices (contiguous: every
    frame inside is kept); ``dropped`` lists (first_frame, frames, reason) of frames removed by
    cleaning (not bad input); ``counts`` are report counters.
    """

    episodes: list[tuple[int, int]]
    dropped: list[tuple[int, int, str]]
    counts: dict[str, int]


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open [a, b) runs where ``mask`` is True."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def clean_episodes(time: np.ndarray, pose: np.ndarray, bad: np.ndarray, *, v_max: float, w_max: float,
                   max_gap_factor: float, jump_speed_factor: float, backwards_eps_m: float,
                   split_backwards: bool, min_episode_frames: int) -> Cleaning:
    """Split one source into clean episodes, as GNM's data processing does.

    A step i-1 -> i between two usable frames starts a new episode when

    * ``time_gap``: dt > ``max_gap_factor`` x the median dt of the source;
    * ``pose_jump``: the planar displacement exceeds ``jump_speed_factor * v_max * dt`` or the yaw
      change exceeds ``jump_speed_factor * w_max * dt`` (odometry resets, teleports);
    * ``backwards``: the displacement along frame i-1's heading is below ``-backwards_eps_m``:
      frame i was reached driving backwards; such frames are dropped (GNM keeps only forward
      driving), so the episode ends before them and the next one starts after them.

    ``bad`` (n,) marks frames already removed as bad input; episodes never span them.  Episodes
    shorter than ``min_episode_frames`` are dropped.
    """
    n = len(time)
    bad = np.asarray(bad, bool)
    counts = {"splits_time_gap": 0, "splits_pose_jump": 0, "splits_backwards": 0, "splits_bad_frame": 0,
              "frames_backwards": 0, "episodes_short": 0, "frames_short": 0}
    dropped: list[tuple[int, int, str]] = []
    if n == 0:
        return Cleaning([], dropped, counts)
    dt = np.diff(time)
    both = ~bad[:-1] & ~bad[1:]
    good_dt = dt[both & np.isfinite(dt) & (dt > 0)]
    median_dt = float(np.median(good_dt)) if len(good_dt) else math.inf
    fwd, left, dyaw = step_motion(np.nan_to_num(pose))
    with np.errstate(invalid="ignore"):
        gap = both & (dt > max_gap_factor * median_dt)
        dist = np.hypot(fwd, left)
        jump = both & ~gap & ((dist > jump_speed_factor * v_max * dt) | (np.abs(dyaw) > jump_speed_factor * w_max * dt))
        back = both & ~gap & ~jump & (fwd < -backwards_eps_m) if split_backwards else np.zeros(n - 1, bool)
    counts["splits_time_gap"] = int(gap.sum())
    counts["splits_pose_jump"] = int(jump.sum())
    drop_back = np.concatenate([[False], back])  # frame i dropped when step i-1 -> i is backwards
    for a, b in _runs(drop_back & ~bad):
        dropped.append((a, b - a, f"driving backwards (frames reached moving more than {backwards_eps_m} m "
                        "against the heading are removed, as in GNM's processing)"))
        counts["frames_backwards"] += b - a
        counts["splits_backwards"] += 1
    usable = ~bad & ~drop_back
    brk = np.concatenate([[False], gap | jump])  # a new episode starts at frame i
    episodes: list[tuple[int, int]] = []
    for a, b in _runs(usable):
        cuts = [a] + [int(i) for i in np.flatnonzero(brk[a + 1:b]) + a + 1] + [b]
        episodes.extend(zip(cuts[:-1], cuts[1:]))
    # Splits where bad frames were removed (inside the source, between two usable stretches).
    for a, b in _runs(bad):
        if a > 0 and b < n and usable[:a].any() and usable[b:].any():
            counts["splits_bad_frame"] += 1
    kept = []
    for a, b in episodes:
        if b - a < min_episode_frames:
            counts["episodes_short"] += 1
            counts["frames_short"] += b - a
            dropped.append((a, b - a, f"episode of {b - a} frames is shorter than min_episode_frames "
                            f"({min_episode_frames})"))
        else:
            kept.append((a, b))
    dropped.sort()
    return Cleaning(kept, dropped, counts)


def validate_times(time: np.ndarray, file: str) -> list[FrameIssue]:
    """Frames whose time is not finite, or not later than the previous frame's (non-monotonic)."""
    issues = []
    for k in np.flatnonzero(~np.isfinite(time)).tolist():
        issues.append(FrameIssue(file, k, f"a finite timestamp, got {time[k]!r}"))
    with np.errstate(invalid="ignore"):
        back = np.flatnonzero(np.diff(time) <= 0) + 1
    for k in back.tolist():
        if np.isfinite(time[k]) and np.isfinite(time[k - 1]):
            issues.append(FrameIssue(file, k, f"timestamps increasing frame to frame, got {time[k]:.6f} s after "
                                     f"{time[k - 1]:.6f} s at frame {k - 1} (non-monotonic)"))
    return issues


def validate_poses(pose: np.ndarray, file: str, what: str = "odometry") -> list[FrameIssue]:
    """Frames whose planar pose has a NaN or inf value."""
    bad = ~np.isfinite(pose).all(axis=1)
    return [FrameIssue(file, k, f"finite {what} (x, y, yaw), got {pose[k].tolist()}")
            for k in np.flatnonzero(bad).tolist()]


#: The largest text file (times, poses, calibration, a split list) ingest reads.
MAX_TEXT_FILE_BYTES = 64 << 20


def read_text_lines(path: Path, what: str, frames: int = 0) -> list[str]:
    """The lines of a small text file; a missing, unreadable, non-regular (a FIFO, a device) or
    oversized file is an InputError."""
    if not path.exists() and not path.is_symlink():
        raise InputError(path, f"{what} ({path.name}); the file is missing", frames=frames)
    raw = read_source_file(path, f"a readable text file ({what})", frames=frames, limit=MAX_TEXT_FILE_BYTES)
    try:
        return raw.decode().splitlines()
    except UnicodeDecodeError as e:
        raise InputError(path, f"a readable text file ({what}): {e}", frames=frames) from None


def safe_key(text: str) -> str:
    """A partition key (folder name) from a source name."""
    out = "".join(c if (c.isalnum() or c in "-_.") else "_" for c in text)
    return out.lstrip(".") or "source"


def unique_keys(refs: list[SourceRef]) -> list[SourceRef]:
    """Make keys unique (two sources whose names sanitise alike) while keeping the order."""
    seen: dict[str, int] = {}
    out = []
    for r in refs:
        k = r.key
        if k in seen:
            seen[k] += 1
            k = f"{k}~{seen[r.key]}"
        else:
            seen[k] = 0
        out.append(SourceRef(k, r.rel, r.split))
    return out
