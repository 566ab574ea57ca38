"""GNM / ViNT / NoMaD trajectory-folder reader (SCAND, SACSoN, TartanDrive, GO Stanford, ...).

Layout::

    <data_folder>/<traj_name>/0.jpg 1.jpg ... (T-1).jpg     no zero padding
    <data_folder>/<traj_name>/traj_data.pkl                 {"position": (T, 2), "yaw": (T,) or (T, 1)}
    <split_dir>/<dataset>/{train,test}/traj_names.txt        optional: one folder name per line

One partition per trajectory folder.  The files store no timestamps: frame k is at k / rate
(the rate comes from the dataset manifest).  Velocities are finite differences of the poses.
``traj_data.pkl`` is unpickled with a restricted unpickler that only builds numpy arrays and
plain containers, so a hostile file cannot run code.
"""

from __future__ import annotations

import importlib
import io
import pickle
from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.stages.ingest_common import (
    FrameIssue,
    Source,
    SourceRef,
    is_hidden,
    read_frame_file,
    read_source_file,
    read_text_lines,
    safe_key,
    unique_keys,
    validate_poses,
)

TRAJ_DATA = "traj_data.pkl"
SPLITS = ("train", "test")


#: The only globals a traj_data.pkl may name: what numpy needs to rebuild plain arrays and scalars
#: (numpy 2 writes numpy._core.*, numpy 1 numpy.core.*; protocol 5 adds _frombuffer, protocol 2
#: encodes bytes with _codecs.encode) and inert container types.  Anything else (e.g.
#: numpy.testing's runstring, os.system) could run code while unpickling and is refused by name.
_NUMPY_GLOBALS = {
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"), ("numpy.core.numeric", "_frombuffer"),
}
_PLAIN_GLOBALS = {("builtins", n) for n in ("dict", "list", "tuple", "set", "frozenset", "int", "float", "complex",
                                             "bool", "str", "bytes", "bytearray")}
_PLAIN_GLOBALS |= {("collections", "OrderedDict"), ("_codecs", "encode")}


class RefusedGlobal(pickle.UnpicklingError):
    """A pickle names a global outside the allow-list (``name`` = ``module.qualname``)."""

    def __init__(self, name: str):
        self.name = name
        super().__init__(name)


def _numpy_global(module: str, name: str):
    """The numpy object of an allowed (module, name), under whichever of numpy._core / numpy.core
    this numpy has (numpy 2 warns when a numpy-1 pickle's numpy.core.numeric is imported)."""
    if module == "numpy":
        return getattr(np, name)
    sub = module.rsplit(".", 1)[1]
    for m in (f"numpy._core.{sub}", f"numpy.core.{sub}"):
        try:
            return getattr(importlib.import_module(m), name)
        except (ImportError, AttributeError):
            continue
    raise RefusedGlobal(f"{module}.{name}")  # pragma: no cover - a numpy without either layout


class _SafeUnpickler(pickle.Unpickler):
    """Unpickles plain numpy arrays and scalars, dicts, lists and numbers only; never runs code."""

    def find_class(self, module, name):
        if (module, name) in _NUMPY_GLOBALS:
            return _numpy_global(module, name)
        if (module, name) in _PLAIN_GLOBALS:
            return super().find_class(module, name)
        raise RefusedGlobal(f"{module}.{name}")


def load_traj_data(path: Path, frames: int) -> dict:
    if not path.exists() and not path.is_symlink():
        raise InputError(path, "traj_data.pkl (position (T, 2), yaw (T,)); the file is missing", frames=frames)
    # never a read that blocks (a FIFO) or does not end (/dev/zero): a regular file of bounded size
    raw = read_source_file(path, "traj_data.pkl, a pickle of {'position': (T, 2), 'yaw': (T,)}", frames=frames)
    try:
        data = _SafeUnpickler(io.BytesIO(raw)).load()
    except RefusedGlobal as e:
        raise InputError(path, f"a pickle of plain numpy arrays {{'position': (T, 2), 'yaw': (T,)}}; it names "
                         f"the global {e.name}, which could run code when unpickled: refused",
                         frames=frames) from None
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise InputError(path, f"a readable pickle of {{'position': (T, 2), 'yaw': (T,)}}: {e}",
                         frames=frames) from None
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise InputError(path, f"a dict with keys 'position' and 'yaw', got {keys}", frames=frames)
    return data


def _split_files(options: dict, dataset: str) -> dict[str, Path]:
    split_dir = options.get("split_dir")
    if not split_dir:
        return {}
    split_dir = Path(split_dir)
    for base in (split_dir / dataset, split_dir):
        found = {s: base / s / "traj_names.txt" for s in SPLITS if (base / s / "traj_names.txt").is_file()}
        if found:
            return found
    raise InputError(split_dir, f"split files {{train,test}}/traj_names.txt under {split_dir}/{dataset} or "
                     f"{split_dir}", frames=0)


def _is_traj(p: Path) -> bool:
    return p.is_dir() and not is_hidden(p.name) and ((p / TRAJ_DATA).is_file() or any(p.glob("*.jpg")))


def list_sources(src: Path, options: dict, dataset: str = "") -> tuple[list[SourceRef], list[dict]]:
    """Trajectory folders, honouring ``traj_names.txt`` splits when a split directory is given.

    ``options["split"]``: ``all`` (every folder; its split recorded when a list names it),
    ``train`` or ``test`` (only the folders that list names; a named folder that is missing is a
    partition that fails with that message).
    """
    if not src.is_dir():
        raise InputError(src, "a folder of GNM trajectory folders (<traj>/0.jpg ..., traj_data.pkl)", frames=0)
    present = sorted(p.name for p in src.iterdir() if _is_traj(p))
    splits = _split_files(options, dataset)
    split_of: dict[str, str] = {}
    for s, f in splits.items():
        for i, line in enumerate(read_text_lines(f, "a list of trajectory folder names"), 1):
            name = line.strip()
            if not name:
                continue
            # a trajectory is a folder of the dataset root: a name that is a path could reach a
            # folder outside --src, which the input fingerprint does not cover
            if "/" in name or "\\" in name or name in (".", "..") or "\x00" in name:
                raise InputError(f, f"line {i}: a trajectory folder name of the dataset root (no '/', "
                                 f"'..'), got {name[:80]!r}", frames=0)
            split_of.setdefault(name, s)
    want = options.get("split") or "all"
    if want == "all":
        names = present
    else:
        if want not in splits:
            raise InputError(options.get("split_dir") or src, f"a {want}/traj_names.txt split file", frames=0)
        names = sorted(n for n, s in split_of.items() if s == want)
    if not names:
        raise InputError(src, "at least one trajectory folder (<traj>/0.jpg ... + traj_data.pkl); found none",
                         frames=0)
    refs = [SourceRef(safe_key(n), n, split_of.get(n)) for n in names]
    return unique_keys(refs), []


def _as_float(a, what: str, path: Path, frames: int) -> np.ndarray:
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(path, f"numeric '{what}': {e}", frames=frames) from None


def count_frames(src: Path, ref: SourceRef, config: dict) -> int | None:
    """The frames of trajectory folder ``ref`` (its .jpg images), to plan its partitions; None when
    it is not a folder (:func:`open_source` then says why)."""
    folder = src / ref.rel
    if not folder.is_dir():
        return None
    return sum(1 for p in folder.glob("*.jpg") if not is_hidden(p.name)) or None


def open_source(src: Path, ref: SourceRef, config: dict) -> Source:
    folder = src / ref.rel
    if not folder.is_dir():
        raise InputError(folder, "a trajectory folder (named in traj_names.txt); it is missing", frames=0)
    rate = config.get("rate")
    if not rate:
        raise InputError(folder, "a frame rate: GNM-format folders store no timestamps; set rate in the dataset "
                         "manifest or pass --rate", frames=0)
    jpgs = {p.stem: p for p in folder.glob("*.jpg") if not is_hidden(p.name)}
    n_img = len(jpgs)
    data = load_traj_data(folder / TRAJ_DATA, n_img)
    pkl = folder / TRAJ_DATA
    position = _as_float(data["position"], "position", pkl, n_img)
    yaw = _as_float(data["yaw"], "yaw", pkl, n_img)
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]  # some releases store (T, 1)
    if position.ndim != 2 or position.shape[1] != 2:
        raise InputError(pkl, f"'position' of shape (T, 2), got {position.shape}", frames=n_img)
    T = position.shape[0]
    if yaw.shape != (T,):
        raise InputError(pkl, f"'yaw' of shape ({T},) or ({T}, 1) (one per position), got {yaw.shape}", frames=n_img)
    if T == 0 and n_img == 0:
        raise InputError(folder, "a non-empty trajectory (traj_data.pkl has no poses and there are no images)",
                         frames=0)
    if n_img != T:
        raise InputError(folder, f"one image per pose: traj_data.pkl has {T} poses, the folder has {n_img} .jpg "
                         "images", frames=max(n_img, T))
    for k in range(T):
        if str(k) not in jpgs:
            raise InputError(folder, f"images named 0.jpg ... {T - 1}.jpg; {k}.jpg is missing", frame=k,
                             frames=T)
    files = [jpgs[str(k)] for k in range(T)]
    pose = np.concatenate([position, yaw[:, None]], axis=1)
    issues: list[FrameIssue] = validate_poses(pose, str(pkl))

    def encoded(k: int) -> bytes:
        return read_frame_file(files[k], "a readable JPEG file", k)

    return Source(
        rel=ref.rel, n=T, time=np.arange(T, dtype=np.float64) / float(rate), pose=pose,
        cmd=np.full((T, 2), np.nan), collision=np.zeros(T, bool), camera=config["camera"], codec="jpeg",
        encoded=encoded, image_file=lambda k: str(files[k]), vel=None, issues=issues,
    )
