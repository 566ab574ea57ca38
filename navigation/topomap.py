"""Topological maps: the paper's subgoal graph, as a saved artefact.

A map is a chain of nodes recorded while a robot was driven (teleoperated) from start to
goal: a node image every ``node_period`` s (2 s, 0.5 Hz in the paper), an edge to the
previous node.  Node 0 is the start, the last node is the goal.

Folder layout (written by :meth:`TopoMap.save`, read by :meth:`TopoMap.load`)::

    map.json            nodes [{index, time s, pose [x, y, yaw] m/rad (odometry frame)}], edges
                        [[i, i+1], ...], robot {name, radius, v_max, w_max, ...}, camera (the
                        camera manifest the images were taken with, mount included), the
                        recording {time, pose, cmd} at its own rate, source (how it was made)
    images/node_000.png ...   the node images, RGB (PNG stores them losslessly)

Poses and commands are what the recording knew (odometry), so a real robot's recording
(any episode store) is a map too (:func:`from_episode_store`).  This module imports neither
the simulator nor torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError

MAP_VERSION = 1


@dataclass
class TopoMap:
    """images (K, H, W, 3) uint8; node_pose (K, 3) [x, y, yaw]; node_time (K,) s; robot, camera:
    manifest dicts; record: {"time" (T,), "pose" (T, 3), "cmd" (T, 2)} numpy; source: JSON-able."""

    images: np.ndarray
    node_pose: np.ndarray
    node_time: np.ndarray
    robot: dict
    camera: dict
    record: dict = field(default_factory=dict)
    source: dict = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return len(self.node_pose)

    @property
    def edges(self) -> list[list[int]]:
        return [[i, i + 1] for i in range(self.n_nodes - 1)]

    @property
    def goal(self) -> np.ndarray:
        return self.node_pose[-1]

    def path_length(self) -> float:
        """Length (m) of the recorded drive (of the node chain when no recording is kept)."""
        p = self.record.get("pose") if self.record else None
        p = self.node_pose if p is None or len(p) < 2 else np.asarray(p)
        return float(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum())

    # ------------------------------------------------------------------ artefact

    def save(self, folder: str | Path) -> Path:
        import cv2  # lazy: loads cv2

        folder = Path(folder)
        (folder / "images").mkdir(parents=True, exist_ok=True)
        for i, img in enumerate(self.images):
            cv2.imwrite(str(folder / "images" / f"node_{i:03d}.png"), np.ascontiguousarray(img[..., ::-1]))
        rec = {k: np.asarray(v).tolist() for k, v in (self.record or {}).items()}
        doc = {"version": MAP_VERSION,
               "nodes": [{"index": i, "time": float(self.node_time[i]), "pose": [float(v) for v in self.node_pose[i]]}
                         for i in range(self.n_nodes)],
               "edges": self.edges, "robot": self.robot, "camera": self.camera, "record": rec,
               "source": self.source}
        (folder / "map.json").write_text(json.dumps(doc, indent=1))
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> "TopoMap":
        import cv2  # lazy: loads cv2

        folder = Path(folder)
        p = folder / "map.json"
        if not p.is_file():
            raise InputError(p, "expected a topological map (map.json, written by exaug navigate or TopoMap.save)")
        try:
            doc = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise InputError(p, f"expected valid JSON: {e}") from None
        nodes = doc.get("nodes") if isinstance(doc, dict) else None
        if not isinstance(nodes, list) or len(nodes) < 2:
            raise InputError(p, "expected 'nodes': a list of at least two nodes (the start and the goal)")
        for key in ("robot", "camera"):
            if not isinstance(doc.get(key), dict):
                raise InputError(p, f"expected '{key}': a mapping (the robot and camera the map was recorded with)")
        imgs: list[np.ndarray] = []
        poses: list = []
        times: list = []
        for k, n in enumerate(nodes):
            try:
                index, pose, t = int(n["index"]), [float(x) for x in n["pose"]], float(n["time"])
            except (KeyError, TypeError, ValueError):
                raise InputError(p, "expected a node {index, pose: [x, y, yaw], time}", frame=k) from None
            if len(pose) != 3 or not all(np.isfinite(pose + [t])):
                raise InputError(p, f"expected a finite pose [x, y, yaw] and time, got {n['pose']!r}, {n['time']!r}",
                                 frame=index)
            f = folder / "images" / f"node_{index:03d}.png"
            im = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if im is None:
                raise InputError(f, "expected the node image (PNG)", frame=index)
            if imgs and im.shape != imgs[0].shape:
                raise InputError(f, f"expected {imgs[0].shape[1]}x{imgs[0].shape[0]} px like the map's first "
                                    f"node, got {im.shape[1]}x{im.shape[0]}", frame=index)
            imgs.append(im[..., ::-1])
            poses.append(pose)
            times.append(t)
        rec = {k: np.asarray(v, np.float64) for k, v in (doc.get("record") or {}).items()}
        return cls(np.stack(imgs), np.array(poses, np.float64), np.array(times, np.float64), doc["robot"],
                   doc["camera"], rec, doc.get("source", {}))


def node_indices(time: np.ndarray, node_period: float = 2.0) -> np.ndarray:
    """Frames that become nodes: the first, then the first frame at or after each further
    ``node_period`` s, and always the last (the goal)."""
    time = np.asarray(time, np.float64)
    targets = time[0] + np.arange(1, int((time[-1] - time[0]) / node_period + 1e-9) + 1) * node_period
    idx = np.searchsorted(time, targets - 1e-9)
    idx = np.unique(np.concatenate([[0], idx[idx < len(time)], [len(time) - 1]]))
    return idx.astype(np.int64)


def from_recording(images_at, time, pose, cmd, robot: dict, camera: dict, node_period: float = 2.0,
                   source: dict | None = None) -> TopoMap:
    """A map from a recorded drive: ``time`` (T,), ``pose`` (T, 3), ``cmd`` (T, 2);
    ``images_at(i)`` returns frame i's image (only the node frames are read)."""
    idx = node_indices(time, node_period)
    imgs = np.stack([np.asarray(images_at(int(i))) for i in idx])
    rec = {"time": np.asarray(time, np.float64), "pose": np.asarray(pose, np.float64),
           "cmd": np.asarray(cmd, np.float64)}
    return TopoMap(imgs, np.asarray(pose, np.float64)[idx], np.asarray(time, np.float64)[idx], dict(robot),
                   dict(camera), rec, dict(source or {}, node_frames=idx.tolist(), node_period=node_period))


def from_episode_store(store_path: str | Path, episode: int = 0, node_period: float = 2.0) -> TopoMap:
    """A map from one episode of an episode store (``exaug ingest``'s output, any dataset):
    its source camera's frames at the working size, its odometry and commands."""
    from exaug.pipeline.stores import EpisodeStore  # lazy: loads numcodecs, zarr

    st = EpisodeStore(store_path)
    a, b = st.episode_bounds(int(episode))
    t = np.asarray(st.data["time"][a:b], np.float64)
    pose = np.asarray(st.data["pose"][a:b], np.float64)
    cmd = np.asarray(st.data["cmd"][a:b], np.float64)
    vel = np.asarray(st.data["vel"][a:b], np.float64)
    cmd = np.where(np.isfinite(cmd), cmd, vel)  # a dataset without commands: its measured velocities
    robot = dict(st.attrs.get("robot") or {})
    robot.setdefault("name", st.attrs.get("dataset", "robot"))
    return from_recording(lambda i: st.rgb(a + i), t - t[0], pose, cmd, robot, st.camera_manifest(episode),
                          node_period, {"kind": "episode_store", "store": str(Path(store_path)), "episode": int(episode)})
