"""Procedural synthetic worlds and mini datasets in the native formats of GS, RECON and KITTI.

Public API::

    from exaug.synth import load_world, generate, World
    world = load_world(DIR, "ep000")          # regenerate an episode's textured world from DIR/_truth
    rgb, zdepth = world.render(camera, pose)  # any Camera (with its mount) at [x, y, yaw] or [x, y, z, yaw]
    world.mesh                                # open3d TriangleMesh (vertex colours), odometry frame

Generation is driven by :class:`exaug.stages.synth.SynthStage` (``exaug synth``); the
layout of the files it writes is in :mod:`exaug.synth.writers`.
"""

from __future__ import annotations

import json
from pathlib import Path

from exaug.pipeline.errors import InputError
from exaug.pipeline.truth import TRUTH_INDEX, WORLD_JSON, dataset_truth, episode_truth
from exaug.synth.generators import KINDS, build_world, generate, world_params
from exaug.synth.world import GENERATOR_VERSION, World

__all__ = ["KINDS", "World", "build_world", "generate", "load_episode_world", "load_world", "load_truth",
           "world_params"]


def load_truth(dataset_dir) -> dict:
    """``DIR/_truth/truth.json`` of a generated dataset (the layout: :mod:`exaug.pipeline.truth`)."""
    p = dataset_truth(dataset_dir) / TRUTH_INDEX
    if not p.is_file():
        raise InputError(p, "expected the ground truth of a synthetic dataset (written by `exaug synth`)")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise InputError(p, f"expected valid JSON: {e}") from None


def load_world(dataset_dir, episode_id: str) -> World:
    """Regenerate the world of episode ``episode_id`` (e.g. "ep000") of a synthetic dataset.

    Reads ``DIR/_truth/<id>/world.json`` and rebuilds the exact mesh and materials
    (checked against the stored triangle count).  ``DIR`` may also be the ``_truth``
    folder itself.
    """
    return _regenerate(dataset_truth(dataset_dir) / str(episode_id), str(episode_id))


def load_episode_world(store, e: int) -> World:
    """The world of episode ``e`` of a store made from a synthetic dataset (its ``truth``
    attribute and ``episodes[e].truth_id``: :func:`exaug.pipeline.truth.episode_truth`)."""
    folder = episode_truth(store, e)
    return _regenerate(folder, folder.name)


def _regenerate(folder: Path, episode_id: str) -> World:
    p = folder / WORLD_JSON
    if not p.is_file():
        raise InputError(p, f"expected world.json of synthetic episode {episode_id!r}")
    try:
        wj = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise InputError(p, f"expected valid JSON: {e}") from None
    for k in ("kind", "seed", "episode", "params"):
        if k not in wj:
            raise InputError(p, f"expected key {k!r} in world.json")
    if wj.get("generator_version") != GENERATOR_VERSION:
        raise InputError(p, f"written by synth generator version {wj.get('generator_version')!r}; this exaug "
                            f"regenerates version {GENERATOR_VERSION!r}: rerun `exaug synth`")
    world, _route = build_world(wj["kind"], int(wj["seed"]), int(wj["episode"]), wj["params"])
    if wj.get("n_triangles") is not None and int(wj["n_triangles"]) != len(world.triangles):
        raise InputError(p, f"regenerated {len(world.triangles)} triangles, world.json says {wj['n_triangles']}: "
                            "the generator changed; rerun `exaug synth`")
    world.info.update({k: wj[k] for k in ("id", "source", "frames", "rate") if k in wj})
    return world
