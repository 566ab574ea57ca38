"""Tiny datasets in the real native layouts, written straight from the published specs
(shared/reference/datasets.md), never through our own synth writer.

Each writer returns what the ingested store must contain (planar poses, times, ...), so a test
can compare the store with the source after the documented conversion.  Images carry their
frame index in their brightness (frame k has mean level ``level(k)``), so a test can tell which
source frame ended up where.
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np

# KITTI odometry sequence 00, calib.txt as released (P0..P3 rectified projections, Tr velo->cam0).
KITTI_00_CALIB = """\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""
KITTI_00_FX = 718.856
KITTI_00_CX = 607.1928
KITTI_00_CY = 185.2157


def level(k: int) -> int:
    """Mean grey level of frame k's image: distinct per frame, well inside 0..255."""
    return 20 + (7 * k) % 200


def frame_image(k: int, size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB: a smooth texture (JPEG-friendly) around level(k)."""
    w, h = size
    rng = np.random.default_rng(seed * 1000 + k)
    small = rng.integers(-12, 13, (max(h // 8, 1), max(w // 8, 1), 3)).astype(np.float32)
    tex = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.clip(level(k) + tex, 0, 255).astype(np.uint8)


def encode(img_rgb: np.ndarray, ext: str) -> bytes:
    ok, buf = cv2.imencode(ext, cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def planar_arc(frames: int, dt: float, speed: float, yaw_rate: float, x0=0.0, y0=0.0, yaw0=0.0) -> np.ndarray:
    """(frames, 3) planar poses driving at constant speed and yaw rate (yaw_rate > 0: left turn)."""
    t = np.arange(frames) * dt
    yaw = yaw0 + yaw_rate * t
    if abs(yaw_rate) < 1e-12:
        x = x0 + speed * t * math.cos(yaw0)
        y = y0 + speed * t * math.sin(yaw0)
    else:
        r = speed / yaw_rate
        x = x0 + r * (np.sin(yaw) - math.sin(yaw0))
        y = y0 - r * (np.cos(yaw) - math.cos(yaw0))
    return np.stack([x, y, yaw], axis=1)


# ----------------------------------------------------------------------------
# KITTI odometry


def planar_to_kitti(pose: np.ndarray, height_noise: float = 0.0) -> np.ndarray:
    """(n, 3, 4) camera-0 poses [R | t] (x right, y down, z forward) of a car at planar poses."""
    n = len(pose)
    T = np.zeros((n, 3, 4))
    for i, (x, y, yaw) in enumerate(pose):
        c, s = math.cos(yaw), math.sin(yaw)
        # R's columns are the camera axes in frame 0's camera axes: right, down, forward.
        T[i, :, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
        T[i, :, 3] = [-y, height_noise * i, x]
    return T


def write_kitti(root: Path, seq: str = "00", frames: int = 12, size=(1241, 376), speed=5.0, yaw_rate=0.2,
                dt=0.1036224, with_poses=True) -> dict:
    """A KITTI odometry tree ``root/{sequences/<seq>/..., poses/<seq>.txt}`` of a left-turning car."""
    seq_dir = root / "sequences" / seq
    (seq_dir / "image_2").mkdir(parents=True, exist_ok=True)
    (seq_dir / "calib.txt").write_text(KITTI_00_CALIB)
    times = np.arange(frames) * dt
    (seq_dir / "times.txt").write_text("".join(f"{t:e}\n" for t in times))
    for k in range(frames):
        (seq_dir / "image_2" / f"{k:06d}.png").write_bytes(encode(frame_image(k, size), ".png"))
    pose = planar_arc(frames, dt, speed, yaw_rate)
    T = planar_to_kitti(pose)
    T[0, :, :3] += 1e-10 * np.array([[1, -1, 0], [0, 1, 1], [-1, 0, 1]])  # "identity up to ~1e-10 noise"
    if with_poses:
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{seq}.txt").write_text("".join(" ".join(f"{v:e}" for v in m.ravel()) + "\n" for m in T))
    return {"pose": pose, "T": T, "time": times, "seq_dir": seq_dir, "pose_file": root / "poses" / f"{seq}.txt",
            "size": size}


# ----------------------------------------------------------------------------
# RECON


def write_recon(root: Path, name: str = "jackal_2019-08-02-16-23-30_0_r00", frames: int = 10, size=(80, 60),
                rate=4.0, speed=0.8, yaw_rate=0.3, commands_2d=True, seed=0) -> dict:
    """``root/recon_release/<name>.hdf5`` with NUL-padded JPEGs and (T, 1) commands."""
    import h5py

    rel = root / "recon_release"
    rel.mkdir(parents=True, exist_ok=True)
    jpegs = [encode(frame_image(k, size, seed), ".jpg") for k in range(frames)]
    pose = planar_arc(frames, 1.0 / rate, speed, yaw_rate, x0=3.0, y0=-1.0, yaw0=0.5)
    v = np.full(frames, speed) + 0.01 * np.arange(frames)
    w = np.full(frames, yaw_rate)
    cv = np.full(frames, speed + 0.05)
    cw = np.linspace(0.2, 0.4, frames)
    col = np.zeros(frames, bool)
    col[frames - 1] = True
    path = rel / f"{name}.hdf5"
    with h5py.File(path, "w") as f:
        f["images/rgb_left"] = np.array(jpegs, dtype=f"S{max(map(len, jpegs)) + 16}")  # fixed length: NUL padded
        f["images/rgb_right"] = np.array(jpegs, dtype=f"S{max(map(len, jpegs)) + 16}")
        f["images/thermal"] = np.zeros((frames, 32, 32))
        f["jackal/position"] = np.stack([pose[:, 0], pose[:, 1], np.full(frames, 0.1)], axis=1)
        f["jackal/yaw"] = pose[:, 2]
        f["jackal/linear_velocity"] = v
        f["jackal/angular_velocity"] = w
        f["jackal/imu/linear_acceleration"] = np.zeros((frames, 3))
        f["jackal/imu/angular_velocity"] = np.zeros((frames, 3))
        f["commands/linear_velocity"] = cv[:, None] if commands_2d else cv
        f["commands/angular_velocity"] = cw[:, None] if commands_2d else cw
        for k in ("any", "physical", "close", "flipped", "stuck", "outside_geofence"):
            f[f"collision/{k}"] = col if k in ("any", "physical") else np.zeros(frames, bool)
        f["gps/latlong"] = np.full((frames, 2), np.nan)
        f["lidar"] = np.full((frames, 360), np.inf)
    return {"path": path, "pose": pose, "vel": np.stack([v, w], 1), "cmd": np.stack([cv, cw], 1),
            "collision": col, "rate": rate, "size": size, "rel": f"recon_release/{name}.hdf5"}


# ----------------------------------------------------------------------------
# GNM trajectory folders (also GO Stanford)


def write_gnm_traj(root: Path, name: str, frames: int = 10, size=(64, 48), rate=4.0, speed=0.4, yaw_rate=0.3,
                   yaw_2d=True, image=None, seed=0) -> dict:
    """``root/<name>/{0.jpg ..., traj_data.pkl}`` with a (T, 1) yaw when ``yaw_2d``."""
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    for k in range(frames):
        img = image(k) if image is not None else frame_image(k, size, seed)
        (d / f"{k}.jpg").write_bytes(encode(img, ".jpg"))
    pose = planar_arc(frames, 1.0 / rate, speed, yaw_rate, x0=1.0, y0=2.0, yaw0=-0.4)
    data = {"position": pose[:, :2].astype(np.float64),
            "yaw": pose[:, 2:3].astype(np.float64) if yaw_2d else pose[:, 2].astype(np.float64)}
    with open(d / "traj_data.pkl", "wb") as fh:
        pickle.dump(data, fh)
    return {"dir": d, "pose": pose, "rate": rate, "size": size}


def write_splits(split_dir: Path, dataset: str, train: list[str], test: list[str]) -> None:
    for s, names in (("train", train), ("test", test)):
        p = split_dir / dataset / s
        p.mkdir(parents=True, exist_ok=True)
        (p / "traj_names.txt").write_text("".join(n + "\n" for n in names))


def theta_raw_frame(k: int, front=(200, 30, 30), rear=(30, 30, 200)) -> np.ndarray:
    """A 1280x720 dual-fisheye frame: the front lens circle one colour, the rear another, and a
    white mark at the top of the front circle (it must end up at the right after turning the
    front crop 90 deg clockwise)."""
    img = np.zeros((720, 1280, 3), np.uint8)
    cv2.circle(img, (310, 321), 280, front, -1)
    cv2.circle(img, (971, 321), 280, rear, -1)
    cv2.rectangle(img, (290, 60), (330, 120), (255, 255, 255), -1)
    img[:, :, 1] = np.clip(img[:, :, 1].astype(int) + k, 0, 255)
    return img


def write_truth(root: Path, dataset: str, episodes: list[tuple[str, str, np.ndarray]], camera: dict) -> None:
    """``root/_truth/truth.json`` + per-episode depth.npy (T, H, W) float16, as the synth convention says."""
    t = root / "_truth"
    t.mkdir(exist_ok=True)
    eps = []
    for ep_id, source, depth in episodes:
        (t / ep_id).mkdir(exist_ok=True)
        np.save(t / ep_id / "depth.npy", depth.astype(np.float16))
        eps.append({"id": ep_id, "source": source, "frames": int(depth.shape[0])})
    (t / "truth.json").write_text(json.dumps({"dataset": dataset, "seed": 0, "camera": camera, "episodes": eps}))
