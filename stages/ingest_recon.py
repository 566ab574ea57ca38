"""RECON reader: ``recon_release/jackal_<date>_<session>_r<NN>.hdf5``, one partition per file.

Keys used (T time steps): ``images/rgb_left`` (T,) fixed-length bytes, one JPEG per element,
NUL-padded to the longest; ``jackal/position`` (T, 3) odometry x, y, z [m]; ``jackal/yaw`` (T,)
[rad]; ``jackal/linear_velocity``, ``jackal/angular_velocity`` (T,) measured [m/s, rad/s];
``commands/linear_velocity``, ``commands/angular_velocity`` (T,) or (T, 1) (releases disagree:
both are accepted); ``collision/any`` (T,) bool.  No timestamps are stored: frame k is at
k / rate, the rate coming from the dataset manifest (or ``--rate``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.stages.ingest_common import (
    FrameIssue,
    Source,
    SourceRef,
    check_regular_file,
    is_hidden,
    safe_key,
    unique_keys,
    validate_poses,
)

IMAGES = "images/rgb_left"
POSITION = "jackal/position"
YAW = "jackal/yaw"
LIN_VEL = "jackal/linear_velocity"
ANG_VEL = "jackal/angular_velocity"
CMD_LIN = "commands/linear_velocity"
CMD_ANG = "commands/angular_velocity"
COLLISION = "collision/any"
COLLISION_PARTS = ("collision/physical", "collision/close", "collision/flipped", "collision/stuck")
REQUIRED = (IMAGES, POSITION, YAW, LIN_VEL, ANG_VEL)


def _root(src: Path) -> Path:
    return src / "recon_release" if (src / "recon_release").is_dir() else src


def list_sources(src: Path, options: dict, dataset: str = "") -> tuple[list[SourceRef], list[dict]]:
    root = _root(src)
    if not root.is_dir():
        raise InputError(src, "a RECON folder (recon_release/jackal_*.hdf5)", frames=0)
    files = sorted(p for p in root.glob("*.hdf5") if not is_hidden(p.name))
    if not files:
        raise InputError(root, "RECON trajectory files jackal_*.hdf5; found none", frames=0)
    refs = [SourceRef(safe_key(p.stem), p.relative_to(src).as_posix()) for p in files]
    return unique_keys(refs), []


#: A dataset may declare at most this many bytes per byte of its file (plus a floor): HDF5 keeps
#: unwritten chunks as fill values, so a 16 KB file can declare 2^27 frames, and reading it would
#: allocate gigabytes before anything could be checked.  JPEG bytes and float series compress far
#: less than this in real files.
MAX_EXPANSION = 256
MIN_ALLOWANCE = 16 << 20


def _check_declared_size(ds, key: str, path: Path, T: int) -> None:
    """InputError before reading ``ds`` when it declares more bytes than its file could hold."""
    declared = int(ds.size) * int(ds.dtype.itemsize)
    limit = MAX_EXPANSION * path.stat().st_size + MIN_ALLOWANCE
    if declared > limit:
        raise InputError(path, f"'{key}' that its file could hold: it declares {ds.shape} of {ds.dtype} "
                         f"({declared} bytes) in a file of {path.stat().st_size} bytes", frames=0)


def _vector(f, key: str, T: int, path: Path, required: bool) -> np.ndarray | None:
    """A (T,) float64 series from a (T,) or (T, 1) dataset."""
    if key not in f:
        if required:
            raise InputError(path, f"the key '{key}' ((T,) float); the file lacks it", frames=T)
        return None
    _check_declared_size(f[key], key, path, T)
    try:
        a = np.asarray(f[key][()], dtype=np.float64)
    except (OSError, ValueError, TypeError) as e:
        raise InputError(path, f"a readable numeric dataset '{key}': {e}", frames=T) from None
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.shape != (T,):
        raise InputError(path, f"'{key}' of shape ({T},) or ({T}, 1) (one value per image), got {a.shape}", frames=T)
    return a


def _jpeg_list(ds, T: int, path: Path, a: int = 0, b: int | None = None) -> list[bytes]:
    """Elements a..b-1 (default all) of images/rgb_left as bytes, trailing NUL padding removed."""
    b = T if b is None else b
    try:
        raw = ds[a:b]
    except (OSError, ValueError) as e:
        raise InputError(path, f"a readable '{IMAGES}' dataset (the file may be truncated): {e}", frames=T) from None
    if raw.dtype.kind in ("S", "V"):
        return [raw[k].tobytes().rstrip(b"\0") for k in range(b - a)]
    if raw.dtype.kind == "O":
        return [bytes(raw[k]).rstrip(b"\0") for k in range(b - a)]
    if raw.dtype == np.uint8 and raw.ndim == 2:
        return [raw[k].tobytes().rstrip(b"\0") for k in range(b - a)]
    raise InputError(path, f"'{IMAGES}' as (T,) fixed-length bytes (one JPEG each), got dtype {raw.dtype} "
                     f"shape {raw.shape}", frames=T)


def count_frames(src: Path, ref: SourceRef, config: dict) -> int | None:
    """The frames of file ``ref`` (its images' first dimension, nothing read), to plan its
    partitions; None when it cannot be counted (:func:`open_source` then says why)."""
    import h5py  # lazy: loads h5py

    path = src / ref.rel
    try:
        check_regular_file(path, "a RECON HDF5 file", frames=0)  # h5py would block on a FIFO
        with h5py.File(path, "r") as f:
            return int(f[IMAGES].shape[0]) if IMAGES in f and f[IMAGES].ndim >= 1 else None
    except (InputError, OSError, ValueError, TypeError):
        return None


def open_source(src: Path, ref: SourceRef, config: dict) -> Source:
    """File ``ref`` as a :class:`Source`: its whole series, checked; the JPEGs of frames
    ``config["frames"]`` = [a, b) only (default all: ``encoded(k)`` for k in that range)."""
    import h5py  # lazy: loads h5py

    path = src / ref.rel
    rate = config.get("rate")
    if not rate:
        raise InputError(path, "a frame rate: RECON files store no timestamps; set rate in the dataset manifest "
                         "or pass --rate", frames=0)
    check_regular_file(path, "a RECON HDF5 file", frames=0)  # h5py would block on a FIFO
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputError(path, f"a readable HDF5 file (it is truncated or corrupt: {e}); its frame count is "
                         "unknown", frames=0) from None
    with f:
        if IMAGES not in f:
            T = _guess_T(f)
            raise InputError(path, f"the key '{IMAGES}' (T,) JPEG bytes; the file lacks it", frames=T)
        ds = f[IMAGES]
        if ds.ndim < 1 or ds.shape[0] == 0:
            raise InputError(path, f"a non-empty trajectory ('{IMAGES}' has no frames)", frames=0)
        T = int(ds.shape[0])
        _check_declared_size(ds, IMAGES, path, T)
        for key in REQUIRED:
            if key not in f:
                raise InputError(path, f"the key '{key}'; the file lacks it", frames=T)
        _check_declared_size(f[POSITION], POSITION, path, T)
        try:
            position = np.asarray(f[POSITION][()], dtype=np.float64)
        except (OSError, ValueError) as e:
            raise InputError(path, f"a readable '{POSITION}': {e}", frames=T) from None
        if position.ndim != 2 or position.shape[0] != T or position.shape[1] not in (2, 3):
            raise InputError(path, f"'{POSITION}' of shape ({T}, 3) (one position per image), got {position.shape}",
                             frames=T)
        yaw = _vector(f, YAW, T, path, True)
        v = _vector(f, LIN_VEL, T, path, True)
        w = _vector(f, ANG_VEL, T, path, True)
        cv = _vector(f, CMD_LIN, T, path, False)
        cw = _vector(f, CMD_ANG, T, path, False)
        notes = []
        if COLLISION in f:
            col = _vector(f, COLLISION, T, path, True) != 0
        else:
            parts = [_vector(f, k, T, path, False) for k in COLLISION_PARTS if k in f]
            col = np.any(np.stack(parts) != 0, axis=0) if parts else np.zeros(T, bool)
            notes.append(f"no '{COLLISION}': collisions from {len(parts)} collision/* keys" if parts
                         else "no collision/* keys: collisions recorded as False")
        if cv is None or cw is None:
            notes.append("no commands/*: commanded velocities recorded as NaN")
        a, b = config.get("frames") or (0, T)
        if not 0 <= a < b <= T:
            raise InputError(path, f"frames {a}..{b - 1} as planned; the file has {T} (it changed during the run)",
                             frames=T)
        jpegs = _jpeg_list(ds, T, path, a, b)
    pose = np.stack([position[:, 0], position[:, 1], yaw], axis=1)
    issues = validate_poses(pose, str(path))
    vel = np.stack([v, w], axis=1)
    bad_pose = {i.frame for i in issues}
    for k in np.flatnonzero(~np.isfinite(vel).all(axis=1)).tolist():
        if k not in bad_pose:
            issues.append(FrameIssue(str(path), k, f"finite measured velocities ({LIN_VEL}, {ANG_VEL}), got "
                                     f"{vel[k].tolist()}"))
    cmd = np.stack([cv if cv is not None else np.full(T, np.nan), cw if cw is not None else np.full(T, np.nan)],
                   axis=1)
    cmd[~np.isfinite(cmd)] = np.nan  # a non-finite command is an unknown command, not a bad frame
    issues.sort(key=lambda i: i.frame)

    def encoded(k: int) -> bytes:
        return jpegs[k - a]

    return Source(
        rel=ref.rel, n=T, time=np.arange(T, dtype=np.float64) / float(rate), pose=pose, cmd=cmd,
        collision=col, camera=config["camera"], codec="jpeg", encoded=encoded,
        image_file=lambda k: f"{path}:{IMAGES}", vel=vel, issues=issues, notes=notes,
    )


def _guess_T(f) -> int:
    """Frames of a file that lacks its images: from the odometry, else unknown (0)."""
    for key in (POSITION, YAW):
        if key in f:
            try:
                return int(f[key].shape[0])
            except (OSError, IndexError, TypeError):
                pass
    return 0
