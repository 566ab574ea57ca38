"""The ground truth of a synthetic dataset, and the one lookup from a store's episode to it.

``exaug synth`` writes, beside a dataset's native-format files (:mod:`exaug.synth.writers`)::

    <dataset>/_truth/truth.json            index: one entry per episode (id, source, frames, rate)
    <dataset>/_truth/<id>/world.json       the generator's recipe (kind, seed, episode, params)
    <dataset>/_truth/<id>/world.ply        the world mesh: odometry frame, metres, z up
    <dataset>/_truth/<id>/ground_z.npy     (T,) float64 ground height under the robot per source frame
    <dataset>/_truth/<id>/depth.npy        (T, H, W) float16 true z-depth per source frame [m]
    <dataset>/_truth/<id>/poses.npy        (T, 3) [x, y, yaw] per source frame

Every store made from such a dataset (episodes, and the depth, clouds and shard stores after it)
names the ``_truth`` folder in its ``truth`` attribute (relative to the store's parent folder)
and each episode's id in ``episodes[e].truth_id``.  :func:`episode_truth` is the lookup from
(store, episode) to the episode's folder; everything that reads a true world goes through it.
"""

from __future__ import annotations

from pathlib import Path

from exaug.pipeline.errors import InputError, StoreError

TRUTH_DIR = "_truth"
TRUTH_INDEX = "truth.json"
WORLD_JSON = "world.json"
WORLD_MESH = "world.ply"
GROUND_Z = "ground_z.npy"
TRUE_DEPTH = "depth.npy"
TRUE_POSES = "poses.npy"


def dataset_truth(dataset_dir: str | Path) -> Path:
    """The ``_truth`` folder of a synthetic dataset's folder (or that folder itself, given it)."""
    d = Path(dataset_dir)
    return d if d.name == TRUTH_DIR else d / TRUTH_DIR


def truth_folder(store) -> Path | None:
    """The ``_truth`` folder a store's ``truth`` attribute names, or None where it names none
    (not a synthetic dataset).  ``store``: any store with ``path`` and ``attrs``."""
    truth = store.attrs.get("truth")
    return (Path(store.path).parent / truth).resolve() if truth else None


def truth_id(store, e: int) -> str:
    """Episode ``e``'s truth id (``episodes[e].truth_id``); InputError where it has none."""
    eps = store.attrs.get("episodes") or []
    tid = eps[e].get("truth_id") if 0 <= e < len(eps) and isinstance(eps[e], dict) else None
    if tid is None:
        raise InputError(store.path, f"an 'episodes[{e}].truth_id' attribute naming the true world "
                                     "(only synthetic episodes have one)")
    return str(tid)


def episode_truth(store, e: int) -> Path:
    """``<truth>/<truth_id>``: the folder of episode ``e``'s ground truth (world.json, world.ply,
    ground_z.npy, ...).  StoreError where the store has no truth, InputError where the episode has none."""
    folder = truth_folder(store)
    if folder is None:
        raise StoreError(f"{store.path}: no 'truth' attribute: the true world needs a synthetic dataset "
                         "(exaug synth)")
    return folder / truth_id(store, e)
