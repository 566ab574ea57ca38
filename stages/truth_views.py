"""The ``truth-render`` stage: the evaluation robot's own recordings of held-out synthetic worlds.

The paper scores its policies on the Vizbot's real recordings: images its own camera took at its
own mount along trajectories in places no policy trained in.  The analogue here: for every frame
of a synthetic dataset's episode store, the true view of the evaluation camera (its model and its
mount on the robot) ray-cast in that episode's world (``exaug.synth.load_world``) at the frame's
pose (``data/pose``, the ground height of the recording, ``_truth/<id>/ground_z.npy``): no depth
estimate, no view synthesis.

The output is an ``exaug.shard/1`` store (:class:`exaug.pipeline.stores.ShardStore`) assembled
like the render stage's (:func:`exaug.pipeline.shard_writer.write_shard`, :func:`~exaug.pipeline.shard_writer.shard_attrs`):
``data/image`` the true views, ``data/valid`` the camera's lens pixels, the episode series, and
the J_geo clouds of the clouds stage run on the dataset's *true* depth (input ``clouds``; its
depth store is input ``depth``).  Its attributes say so: ``views: "true"``, ``method: "ray-cast"``.
It also records ``near_obstacle`` (:func:`exaug.synth.generators.path_obstacle_proximity` over every
episode, for the radii of ``config["radii"]`` and goal paths of ``pair_window`` frames): how
often the held-out paths pass within r_s of an obstacle.

Partitions are frame ranges of ``block_frames`` frames (or ``--partition-frames``), as render's.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from exaug.pipeline.depth_inputs import (
    BACKPROJECT_PARAMS,
    episode_segments,
    frame_partitions,
    open_inputs,
)
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.runner import PartResult, Stage, partition_range
from exaug.pipeline.schemas import pair_window
from exaug.pipeline.shard_writer import save_render_part, shard_attrs, write_shard
from exaug.pipeline.stores import CloudStore, EpisodeStore, store_height_band
from exaug.pipeline.truth import GROUND_Z, episode_truth
from exaug.pipeline.viewsynth import offpath_offsets
from exaug.synth import load_episode_world
from exaug.synth.generators import path_obstacle_proximity

#: Views of a true-view shard (its ``views`` attribute); a rendered shard has none.
TRUE_VIEWS = "true"


def frame_pose(es, e: int, i: int, cache: dict) -> list[float]:
    """[x, y, z, yaw] of global frame ``i`` (episode ``e``): ``data/pose`` on the ground height
    the recording stood on (``ground_z.npy`` at its source frame; [x, y, yaw] without one)."""
    folder = episode_truth(es, e)
    if ("gz", folder) not in cache:
        p = folder / GROUND_Z
        cache[("gz", folder)] = np.load(p).astype(np.float64) if p.is_file() else None
    x, y, yaw = (float(v) for v in es.data["pose"][i])
    gz = cache[("gz", folder)]
    if gz is None:
        return [x, y, yaw]
    return [x, y, float(gz[int(es.data["source_frame"][i])]), yaw]


def offset_pose(pose: list[float], offset) -> list[float]:
    """[x, y, yaw] (world frame) of a robot at ``pose`` ([x, y, yaw] or [x, y, z, yaw]) moved by
    ``offset`` [dx, dy, dyaw] in its own frame (x forward, y left): the off-path view's pose.  It
    stands on the ground where it is (the world's ground height there), not at the recording's."""
    dx, dy, dyaw = (float(v) for v in offset)
    x, y, yaw = pose[0], pose[1], pose[-1]
    c, s = math.cos(yaw), math.sin(yaw)
    return [x + c * dx - s * dy, y + s * dx + c * dy, yaw + dyaw]


def episode_world(es, e: int, cache: dict):
    """Episode ``e``'s world, one at a time in ``cache`` (a frame range rarely spans more than two
    episodes)."""
    folder = episode_truth(es, e)
    if ("world", folder) not in cache:
        cache.clear()
        cache[("world", folder)] = load_episode_world(es, e)
    return cache[("world", folder)]


class TruthViewStage(Stage):
    """episodes (synthetic, with truth) + true depth + its clouds x evaluation camera -> exaug.shard/1.

    config: {"camera": camera dict (validate_camera), "camera_name": str, "radii": [r_s, ...] m
    of the ``near_obstacle`` record (default: the evaluation robot's radius is the caller's to give),
    "offpath": {lateral m, yaw rad, seed} (optional)}.  With ``offpath`` every frame also gets the
    true view from a robot offset as the render stage's off-path views are (``viewsynth.offpath_offsets``,
    the same arrays ``data/offpath_image``, ``data/offpath_valid``, ``data/offpath``): the
    evaluation's off-path starts (evaluation/predictors.py).
    """

    name = "truth-render"
    version = "1"
    PARAMS = {"block_frames": BACKPROJECT_PARAMS["block_frames"]}  # render's partitioning

    def _camera(self):
        from exaug.pipeline.cameras import Camera  # lazy: loads torch

        if not self.config.get("camera"):
            raise StageError(f"{self.label}: expected the evaluation camera (config 'camera')")
        return Camera.from_manifest(self.config["camera"])

    def partitions(self) -> list[str]:
        n = EpisodeStore(self.inputs["episodes"].path).n_frames
        return frame_partitions(self, n, self.params["block_frames"])

    def process(self, key: str, work: Path) -> PartResult:
        es, _ds = open_inputs(self)
        cam = self._camera()
        mask = np.asarray(cam.valid_mask(), bool)
        a, b = partition_range(key)
        images = np.zeros((b - a, cam.height, cam.width, 3), np.uint8)
        valid = np.broadcast_to(mask, (b - a, *mask.shape)).copy()
        off = self.config.get("offpath")
        offsets = offpath_offsets(range(a, b), off["lateral"], off["yaw"], off.get("seed", 0)) if off else None
        oimages = np.zeros_like(images) if off else images[:0]  # filled only with offpath
        cache: dict = {}
        for e, s, t in episode_segments(es, a, b):
            world = episode_world(es, e, cache)
            for i in range(s, t):
                pose = frame_pose(es, e, i, cache)
                rgb, _z = world.render(cam, pose)
                images[i - a] = rgb
                if offsets is not None:
                    oimages[i - a], _z = world.render(cam, offset_pose(pose, offsets[i - a]))
        extra = {"offpath_image": oimages, "offpath_valid": valid, "offpath": offsets} if off else {}
        save_render_part(work, a, b, es.n_frames, self.params["block_frames"], image=images, valid=valid, **extra)
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a})

    def finalize(self, results, parts, final: Path) -> dict:
        es, ds = open_inputs(self)
        if "clouds" not in self.inputs:
            raise StageError(f"{self.label}: missing input 'clouds' (the clouds store of the true depth)")
        cs = CloudStore(self.inputs["clouds"].path)
        if cs.n_frames != es.n_frames:
            raise StoreError(f"{cs.path}: clouds store has {cs.n_frames} frames, the episode store {es.path} "
                             f"{es.n_frames}")
        if ds.attrs.get("estimator") != "gt":
            raise StageError(f"{self.label}: the J_geo clouds of true views come from true depth, got depth "
                             f"estimator {ds.attrs.get('estimator')!r}")
        near = self._near_obstacle(es, cs, path_obstacle_proximity)
        cam = self._camera()
        attrs = shard_attrs(self, es, ds, cs, self.config["camera"], self.config.get("camera_name"),
                            {"method": "ray-cast", "views": TRUE_VIEWS, "near_obstacle": near,
                             **({"offpath": dict(self.config["offpath"])} if self.config.get("offpath") else {})})
        write_shard(final, attrs, es, cs, (cam.height, cam.width), self.params["block_frames"],
                    (parts[k] / "render.npz" for k in parts))
        return {"near_obstacle": near}

    def _near_obstacle(self, es, cs, proximity) -> dict:
        """``path_obstacle_proximity`` pooled over the episodes (frames and goal paths counted once)."""
        radii = [float(r) for r in self.config.get("radii") or []]
        if not radii:
            return {}
        window = pair_window(es.attrs) or 1  # N_p of the store, else of its format
        band = store_height_band(cs)  # the band its clouds were cut to
        heights = tuple(float(h) for h in np.linspace(float(band[0]), float(band[1]), 3))
        frames = np.zeros(len(radii))
        paths = np.zeros(len(radii))
        nf = npth = 0
        cache: dict = {}
        for e in range(es.n_episodes):
            a, b = es.episode_bounds(e)
            world = episode_world(es, e, cache)
            p = proximity(world, np.asarray(es.data["pose"][a:b], np.float64), radii, window, heights)
            frames += np.asarray(p["frames"]) * p["n_frames"]
            paths += np.asarray(p["paths"]) * p["n_paths"]
            nf += p["n_frames"]
            npth += p["n_paths"]
        return {"r_s": radii, "window": window, "heights": list(heights), "n_frames": nf, "n_paths": npth,
                "frames": [float(x) for x in frames / max(nf, 1)], "paths": [float(x) for x in paths / max(npth, 1)]}


__all__ = ["TRUE_VIEWS", "TruthViewStage", "episode_world", "frame_pose"]
