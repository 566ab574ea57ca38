"""Small synthetic shard stores (``exaug.shard/1``) for tests and benchmarks.

A robot drives a smooth curve past boxes set beside its path; every frame gets a random
image (tests do not need a meaningful view), the recorded pose / velocity, and a
J_geo cloud made of the boxes' surface points in the collision height band, in the
frame's robot frame.  Optionally the boxes are also written as a ``_truth`` world mesh
(``world.ply``, odometry frame) so evaluation can check collisions against it, as it
does with the synthetic datasets' ground truth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from exaug.pipeline.integrity import manifest_digest
from exaug.pipeline.stores import SHARD_SCHEMA, StoreWriter
from exaug.pipeline.truth import GROUND_Z, TRUTH_INDEX, WORLD_MESH
from exaug.pipeline.viewsynth import offpath_offsets
from exaug.trainer.geometry import relative_pose

#: Boxes beside the path: (fraction of the episode, side offset m (+ left), half size m, height m).
#: Their near faces are 0.45 m from the path: a robot of r_s > 0.45 m on the recorded path collides.
DEFAULT_BOXES = ((0.35, 0.65, 0.2, 1.0), (0.7, -0.65, 0.2, 0.8))


def episode_boxes(pose: np.ndarray, boxes=DEFAULT_BOXES) -> list[tuple]:
    """Axis-aligned boxes (centre x, centre y, half x, half y, height) [m] of one episode, placed at
    fractions of its path ``pose`` (T, 3) and offset sideways from it."""
    out = []
    for frac, side, half, h in boxes:
        x, y, yaw = pose[int(frac * (len(pose) - 1))]
        out.append((x - side * np.sin(yaw), y + side * np.cos(yaw), half, half, h))
    return out


def box_surface_points(boxes, spacing: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Points (M, 3) on the vertical faces of each box [m] and their area weights (M,) [m^2]."""
    pts = []
    for cx, cy, hx, hy, h in boxes:
        zs = np.arange(spacing / 2, h, spacing)
        for (x0, y0), (x1, y1) in (((-hx, -hy), (hx, -hy)), ((hx, -hy), (hx, hy)),
                                   ((hx, hy), (-hx, hy)), ((-hx, hy), (-hx, -hy))):
            n = max(int(round(np.hypot(x1 - x0, y1 - y0) / spacing)), 1)
            t = (np.arange(n) + 0.5) / n
            xs, ys = cx + x0 + t * (x1 - x0), cy + y0 + t * (y1 - y0)
            X, Z = np.meshgrid(np.arange(n), zs, indexing="ij")
            pts.append(np.stack([xs[X.ravel()], ys[X.ravel()], Z.ravel()], axis=1))
    p = np.concatenate(pts).astype(np.float32) if pts else np.zeros((0, 3), np.float32)  # no boxes: an empty world
    return p, np.full(len(p), spacing * spacing, np.float32)


def trajectory(frames: int, rate: float, speed: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Poses (T, 3) [x, y, yaw] and velocities (T, 2) [v, w] of a weaving drive along +x."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / rate
    phase = rng.uniform(0, 2 * np.pi)
    w = 0.25 * np.sin(0.6 * t + phase)
    v = np.full(frames, speed) * rng.uniform(0.8, 1.0)
    pose = np.zeros((frames, 3))
    for i in range(1, frames):
        yaw = pose[i - 1, 2] + w[i - 1] / rate
        mid = 0.5 * (pose[i - 1, 2] + yaw)
        pose[i] = [pose[i - 1, 0] + v[i - 1] / rate * np.cos(mid), pose[i - 1, 1] + v[i - 1] / rate * np.sin(mid), yaw]
    pose[:, 1] -= pose[0, 1]
    return pose, np.stack([v, w], axis=1)


def write_synthetic_shard(path: str | Path, dataset: str = "gs", episodes: int = 2, frames: int = 30,
                          size: tuple[int, int] = (64, 64), rate: float = 3.0, speed: float = 0.5,
                          pair_window: int = 12, seed: int = 0, boxes=DEFAULT_BOXES, with_truth: bool = True,
                          cloud_radius: float = 3.0, band: tuple[float, float] | None = None,
                          robot: dict | None = None, image_fn=None, camera_name: str = "synthetic",
                          offpath: dict | None = None, valid=None) -> Path:
    """Write a finished synthetic shard store at ``path`` (a ``.zarr`` folder) and return it.

    ``size`` is the image (w, h) [px]; ``boxes`` see :data:`DEFAULT_BOXES`.  ``image_fn(pose)``,
    given the poses (N, 3) of every frame, returns their images (N, h, w, 3) uint8 (a view that
    follows the motion, for tests of image prediction); default random pixels.  ``valid``: the
    frames' ``data/valid`` (N, h, w) bool (a lens that covers part of the image); default all.  With ``with_truth`` the boxes are
    also saved as
    ``<path.parent>/_truth_<stem>/<ep>/world.ply`` and the shard's ``truth`` attribute points there.
    ``offpath`` {lateral, yaw, seed}: also off-path arrays as the render stage writes them, the
    offsets of ``viewsynth.offpath_offsets`` and as images the recorded ones inverted (255 - I),
    so a test can tell which view a sample used.
    """
    if band is None:
        # This writer stands in for the clouds and render stages: it takes their band, and
        # records it in the shard as they do (the trainer reads it from there).
        from exaug.pipeline.backproject import HEIGHT_BAND  # lazy: loads torch

        band = HEIGHT_BAND
    path = Path(path)
    w_px, h_px = size
    rng = np.random.default_rng(seed)
    poses, vels, eps, ep_boxes = [], [], [], []
    for e in range(episodes):
        p, v = trajectory(frames, rate, speed, seed * 1000 + e)
        poses.append(p)
        vels.append(v)
        eps.append(np.full(frames, e))
        ep_boxes.append(episode_boxes(p, boxes))
    world = [box_surface_points(b) for b in ep_boxes]
    pose, vel, episode = np.concatenate(poses), np.concatenate(vels), np.concatenate(eps)
    n = len(pose)
    cl_pts, cl_w, offsets = [], [], [0]
    for i in range(n):
        world_pts, world_w = world[episode[i]]
        # World points in the frame's robot frame: rotate the horizontal offset by -yaw.
        rel = relative_pose(pose[i], np.concatenate([world_pts[:, :2], np.zeros((len(world_pts), 1))], axis=1))
        q = np.concatenate([rel[:, :2], world_pts[:, 2:3]], axis=1)
        keep = (np.hypot(q[:, 0], q[:, 1]) < cloud_radius) & (q[:, 2] >= band[0]) & (q[:, 2] <= band[1])
        cl_pts.append(q[keep].astype(np.float32))
        cl_w.append(world_w[keep])
        offsets.append(offsets[-1] + int(keep.sum()))
    truth_rel = None
    ep_attrs = [{"source": f"traj_{e:03d}", "split": "all", "truth_id": f"ep{e:03d}", "first_source_frame": 0}
                for e in range(episodes)]
    if with_truth:
        truth_dir = path.parent / f"_truth_{path.stem}"
        _write_truth(truth_dir, dataset, ep_boxes, ep_attrs, frames)
        truth_rel = truth_dir.name
    robot = robot or {"name": "turtlebot2", "radius": 0.18, "v_max": speed, "w_max": 1.5}
    camera = {"model": "pinhole", "width": w_px, "height": h_px, "fx": w_px / 2, "fy": w_px / 2,
              "cx": (w_px - 1) / 2, "cy": (h_px - 1) / 2, "mount": {"xyz": [0.2, 0.0, 0.3], "rpy": [0, 0, 0]}}
    attrs = {"camera": camera, "camera_name": camera_name, "dataset": dataset, "rate": rate, "robot": robot,
             "pair_window": pair_window, "depth_estimator": "gt", "depth_metric": True,
             "height_band": list(band), "cloud_radius": cloud_radius, "fingerprints": {},
             "provenance": {"writer": "exaug.trainer.synthetic", "seed": seed},
             "truth": truth_rel, "episodes": ep_attrs}
    if offpath:
        attrs["offpath"] = dict(offpath)
    wr = StoreWriter(path, SHARD_SCHEMA, attrs=attrs)
    img = wr.appender("data/image", (n, h_px, w_px, 3), np.uint8)
    wr_images = (rng.integers(0, 256, size=(n, h_px, w_px, 3), dtype=np.uint8) if image_fn is None
                 else np.asarray(image_fn(pose), np.uint8))
    img.append(wr_images)
    vmask = wr.appender("data/valid", (n, h_px, w_px), bool)
    vmask.append(np.ones((n, h_px, w_px), bool) if valid is None else np.broadcast_to(valid, (n, h_px, w_px)))
    if offpath:
        wr.appender("data/offpath_image", (n, h_px, w_px, 3), np.uint8).append(255 - np.asarray(wr_images))
        wr.appender("data/offpath_valid", (n, h_px, w_px), bool).append(np.ones((n, h_px, w_px), bool))
        wr.write("data/offpath", offpath_offsets(range(n), offpath["lateral"], offpath["yaw"], offpath.get("seed", 0)))
    wr.write("data/time", np.concatenate([np.arange(frames) / rate for _ in range(episodes)]))
    wr.write("data/pose", pose)
    wr.write("data/vel", vel)
    wr.write("data/cmd", np.full((n, 2), np.nan))
    wr.write("data/collision", np.zeros(n, bool))
    wr.write("data/source_frame", np.concatenate([np.arange(frames) for _ in range(episodes)]).astype(np.int64))
    wr.write("data/episode", episode.astype(np.int64))
    wr.write("meta/episode_ends", (np.arange(1, episodes + 1) * frames).astype(np.int64))
    wr.write("clouds/points", np.concatenate(cl_pts).reshape(-1, 3))
    wr.write("clouds/weights", np.concatenate(cl_w))
    wr.write("clouds/offsets", np.asarray(offsets, np.int64))
    wr.close()
    (path / "_stage.json").write_text(json.dumps({"stage": "synthetic-shard", "fingerprint": f"synthetic-{seed}",
                                                  "file_manifest": {"sha256": manifest_digest(path)}}))
    return path


def _write_truth(truth_dir: Path, dataset: str, ep_boxes, ep_attrs, frames: int) -> None:
    import open3d as o3d  # lazy: loads open3d

    truth_dir.mkdir(parents=True, exist_ok=True)
    for ep, boxes in zip(ep_attrs, ep_boxes):
        mesh = o3d.geometry.TriangleMesh()
        for cx, cy, hx, hy, h in boxes:
            b = o3d.geometry.TriangleMesh.create_box(2 * hx, 2 * hy, h)
            b.translate((cx - hx, cy - hy, 0.0))
            mesh += b
        ground = o3d.geometry.TriangleMesh.create_box(40.0, 40.0, 0.01)
        ground.translate((-10.0, -20.0, -0.01))
        mesh += ground
        d = truth_dir / ep["truth_id"]
        d.mkdir(exist_ok=True)
        o3d.io.write_triangle_mesh(str(d / WORLD_MESH), mesh)
        np.save(d / GROUND_Z, np.zeros(frames, np.float32))
    (truth_dir / TRUTH_INDEX).write_text(json.dumps({
        "dataset": dataset, "seed": 0, "camera": {},
        "episodes": [{"id": e["truth_id"], "source": e["source"], "frames": frames} for e in ep_attrs]}))
