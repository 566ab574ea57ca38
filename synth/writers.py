"""Writers of one synthetic episode in a dataset's native layout, plus its ground truth.

Native layouts (shared/reference/datasets.md), relative to the dataset folder ``DIR``:

* gs:    ``<traj>/0.jpg .. (T-1).jpg`` (raw Ricoh Theta S dual-fisheye 1280x720) and
         ``<traj>/traj_data.pkl`` ({"position": (T, 2) f64, "yaw": (T,) f64}), GNM format.
* recon: ``recon_release/jackal_<YYYY-MM-DD-HH-MM-SS>_<session>_r<NN>.hdf5`` with the release's
         key set (JPEG bytes in fixed-length ``|S<maxlen>`` arrays, odometry, IMU, commands,
         collision flags, GPS, 360-beam lidar, thermal, illuminance).
* kitti: ``sequences/XX/image_2/NNNNNN.png``, ``sequences/XX/velodyne/NNNNNN.bin``,
         ``sequences/XX/calib.txt``, ``sequences/XX/times.txt`` and ``poses/XX.txt``.

Ground truth of episode ``id`` goes to ``DIR/_truth/<id>/``: ``depth.npy`` (T, H, W) float16
z-depth at native resolution, ``poses.npy`` (T, 3) [x, y, yaw], ``ground_z.npy`` (T,),
``world.ply`` and ``world.json``.  Every byte is a function of (kind, seed, episode,
frames, camera, robot, options): no timestamps, fixed encoder settings, fixed HDF5 layout.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np

import exaug.synth.textures as tx
from exaug.pipeline.truth import GROUND_Z, TRUE_DEPTH, TRUE_POSES, TRUTH_DIR, WORLD_JSON, WORLD_MESH
from exaug.synth.generators import generate, world_params
from exaug.synth.world import RayGrid, World, base_matrix

#: JPEG quality of the raw streams (Theta S USB stream, RECON ELP), PNG level of KITTI.
GS_JPEG_QUALITY = 90
RECON_JPEG_QUALITY = 85
KITTI_PNG_LEVEL = 1

#: KITTI odometry sequence 00 calib.txt, verbatim values (P0..P3 rectified projections and Tr
#: velodyne -> rectified cam0).  Written with %.12e like the devkit's files.
KITTI_00_CALIB = {
    "P0": [7.188560e02, 0.0, 6.071928e02, 0.0, 0.0, 7.188560e02, 1.852157e02, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P1": [7.188560e02, 0.0, 6.071928e02, -3.861448e02, 0.0, 7.188560e02, 1.852157e02, 0.0, 0.0, 0.0, 1.0, 0.0],
    "P2": [7.188560e02, 0.0, 6.071928e02, 4.538225e01, 0.0, 7.188560e02, 1.852157e02, -1.130887e-01,
           0.0, 0.0, 1.0, 3.779761e-03],
    "P3": [7.188560e02, 0.0, 6.071928e02, -3.372877e02, 0.0, 7.188560e02, 1.852157e02, 2.369057e00,
           0.0, 0.0, 1.0, 4.915215e-03],
    "Tr": [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
           -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
           9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
}

#: A 64-beam spinning lidar in the velodyne frame (x forward, y left, z up): HDL-64E-like
#: elevations from +2 deg to -24.8 deg, 1024 azimuth steps, 120 m range.
VELO_ELEVATIONS_DEG = np.linspace(2.0, -24.8, 64)
VELO_AZIMUTHS = 1024
VELO_RANGE = 120.0

#: RECON's planar lidar height above the ground and range, and the GPS origin used for the
#: synthetic lat/long (odometry x points east rotated by a per-episode heading).
RECON_LIDAR_HEIGHT = 0.40
RECON_LIDAR_RANGE = 30.0
GPS_ORIGIN = (37.9150, -122.3340, 10.0)  # deg, deg, m
EARTH_RADIUS = 6378137.0


def episode_id(episode: int) -> str:
    return f"ep{episode:03d}"


def episode_source(kind: str, seed: int, episode: int) -> str:
    """The native relative path of an episode (a GNM folder, an HDF5 file, a KITTI sequence)."""
    if kind == "gs":
        return f"gs_synth_s{seed}_{episode:03d}"
    if kind == "recon":
        # A deterministic recording date: one day per seed, one 10-minute slot per episode.
        t = _dt.datetime(2019, 6, 1, 9, 0, 0) + _dt.timedelta(days=seed % 300, minutes=10 * episode,
                                                               seconds=(7 * episode + 3 * seed) % 60)
        return f"recon_release/jackal_{t.strftime('%Y-%m-%d-%H-%M-%S')}_{seed % 10}_r{episode:02d}.hdf5"
    if kind == "kitti":
        if episode > 99:
            raise ValueError("KITTI sequences are numbered 00-99: at most 100 episodes")
        return f"sequences/{episode:02d}"
    raise ValueError(kind)


def _right_camera(camera_dict: dict, baseline: float = 0.10) -> dict:
    """The stereo partner of RECON's left camera: the same lens ``baseline`` m to the right."""
    d = json.loads(json.dumps(camera_dict))
    xyz = list(d["mount"]["xyz"])
    yaw = d["mount"]["rpy"][2]
    xyz[0] += baseline * math.sin(yaw)
    xyz[1] -= baseline * math.cos(yaw)
    d["mount"] = {"xyz": xyz, "rpy": list(d["mount"]["rpy"])}
    d["name"] = (d.get("name") or "camera") + "_right"
    return d


def _jpeg(rgb: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_OPTIMIZE, 0])
    if not ok:  # pragma: no cover
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def _png(path: Path, rgb: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, KITTI_PNG_LEVEL])
    if not ok:  # pragma: no cover
        raise RuntimeError("PNG encoding failed")
    path.write_bytes(buf.tobytes())


def camera_grids(kind: str, camera_dict: dict, stereo: bool = True) -> dict:
    """The :class:`RayGrid` of every camera an episode of ``kind`` renders through, by role
    ("main"; RECON also "right" when ``stereo`` and "thermal").  Needs the camera library
    (torch): built once in the parent process, then handed to the workers as plain numpy."""
    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    cam = Camera.from_manifest(camera_dict)
    grids = {"main": RayGrid.of(cam)}
    if kind == "recon":
        if stereo:
            grids["right"] = RayGrid.of(Camera.from_manifest(_right_camera(camera_dict)))
        grids["thermal"] = RayGrid.of(cam.resize(32, 32))
    return grids


def write_episode(kind: str, seed: int, episode: int, frames: int, camera_dict: dict, robot: dict | None,
                  work: Path, stereo: bool = True, velodyne: bool = True, grids: dict | None = None,
                  clutter: float = 0.0) -> dict:
    """Generate one episode and write its native files and truth under ``work`` (as under ``DIR``).

    ``grids``: :func:`camera_grids` of ``camera_dict`` (computed here when None; passing them
    keeps torch out of the calling process).  ``clutter``: obstacles per 10 m beside the route
    (:func:`exaug.synth.generators.world_params`; 0 = none, the bytes of a world without the knob).
    Returns {"id", "source", "frames", "rays", "rate", "world": counts}.
    """
    work = Path(work)
    if grids is None:
        grids = camera_grids(kind, camera_dict, stereo)
    P = world_params(kind, frames, robot, clutter)
    world, dr = generate(kind, seed, episode, P)
    cam = grids["main"]
    T = frames
    gz = world.ground_z(dr.pose[:, :2])
    eid, source = episode_id(episode), episode_source(kind, seed, episode)
    tdir = work / TRUTH_DIR / eid
    tdir.mkdir(parents=True, exist_ok=True)
    depth = np.lib.format.open_memmap(tdir / TRUE_DEPTH, mode="w+", dtype=np.float16, shape=(T, *cam.shape))
    poses4 = [(float(p[0]), float(p[1]), float(z), float(p[2])) for p, z in zip(dr.pose, gz)]
    rays = 0
    n_valid = cam.n_valid
    if kind == "gs":
        out = work / source
        out.mkdir(parents=True, exist_ok=True)
        for i, pose in enumerate(poses4):
            rgb, z = world.render(cam, pose)
            depth[i] = z
            (out / f"{i}.jpg").write_bytes(_jpeg(rgb, GS_JPEG_QUALITY))
        rays += T * n_valid
        with open(out / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": dr.pose[:, :2].astype(np.float64).copy(),
                         "yaw": dr.pose[:, 2].astype(np.float64).copy()}, fh, protocol=4)
    elif kind == "recon":
        rays += _write_recon(world, dr, grids, poses4, gz, depth, work / source, P, stereo, seed, episode)
    elif kind == "kitti":
        rays += _write_kitti(world, dr, cam, poses4, depth, work, source, episode, velodyne)
    depth.flush()
    del depth
    np.save(tdir / TRUE_POSES, dr.pose.astype(np.float64))
    np.save(tdir / GROUND_Z, np.asarray(gz, np.float64))
    world.write_ply(tdir / WORLD_MESH)
    wj = world.to_json()
    wj.update({"id": eid, "source": source, "frames": T, "rate": P["rate"], "camera": camera_dict,
               "robot": {k: P[k] for k in ("radius", "v_max", "w_max", "height")},
               "time": dr.time.tolist(), "velocity": dr.vel.tolist(), "command": dr.cmd.tolist()})
    (tdir / WORLD_JSON).write_text(json.dumps(wj, indent=1, sort_keys=True))
    return {"id": eid, "source": source, "frames": T, "rays": int(rays), "rate": P["rate"],
            "world": {k: v for k, v in world.info.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}}


# ----------------------------------------------------------------------------- RECON


def _write_recon(world: World, dr, grids, poses4, gz, depth, path: Path, P, stereo, seed, episode):
    import h5py  # lazy: loads h5py

    T = len(poses4)
    left, right, thermal, lidar = [], [], np.zeros((T, 32, 32)), np.zeros((T, 360))
    cam, cam_t = grids["main"], grids["thermal"]
    cam_r = grids.get("right") if stereo else None
    rays = 0
    n_valid = cam.n_valid
    for i, pose in enumerate(poses4):
        rgb, z = world.render(cam, pose)
        depth[i] = z
        left.append(_jpeg(rgb, RECON_JPEG_QUALITY))
        rays += n_valid
        if cam_r is not None:
            rgb_r, _z = world.render(cam_r, pose)
            right.append(_jpeg(rgb_r, RECON_JPEG_QUALITY))
            rays += n_valid
        # Thermal is a proxy: a 32x32 view's brightness mapped to 10-35 degC (no thermal model).
        small, _ = world.render(cam_t, pose)
        thermal[i] = 10.0 + 25.0 * small.astype(np.float64).mean(-1) / 255.0
        lidar[i] = world.planar_scan(pose, RECON_LIDAR_HEIGHT, 360, RECON_LIDAR_RANGE)
        rays += 360 + 1024
    v, w = dr.vel[:, 0], dr.vel[:, 1]
    yaw = dr.pose[:, 2]
    acc = np.stack([dr.accel, v * w, np.full(T, 9.80665)], 1)  # body frame: forward, centripetal, gravity
    gyro = np.stack([np.zeros(T), np.zeros(T), w], 1)
    clear = world.clearance(dr.pose[:, :2], gz, heights=(0.1, 0.5 * P["height"], P["height"]))
    close = clear < P["radius"] + 0.15
    rng = np.random.default_rng([seed, episode, 7])
    heading0 = float(rng.uniform(0, 2 * math.pi))  # odometry x axis in ENU
    c0, s0 = math.cos(heading0), math.sin(heading0)
    east = c0 * dr.pose[:, 0] - s0 * dr.pose[:, 1]
    north = s0 * dr.pose[:, 0] + c0 * dr.pose[:, 1]
    lat0, lon0, alt0 = GPS_ORIGIN
    lat = lat0 + np.degrees(north / EARTH_RADIUS)
    lon = lon0 + np.degrees(east / (EARTH_RADIUS * math.cos(math.radians(lat0))))
    ve = v * np.cos(yaw + heading0)
    vn = v * np.sin(yaw + heading0)
    path.parent.mkdir(parents=True, exist_ok=True)

    def fixed(blobs):
        n = max(len(b) for b in blobs)
        return np.array(blobs, dtype=f"|S{n}")

    with h5py.File(path, "w", libver="earliest") as f:
        def put(key, arr):
            f.create_dataset(key, data=arr, track_times=False)

        put("android/illuminance", np.full(T, 12000.0))
        put("collision/any", close.copy())
        put("collision/close", close.copy())
        put("collision/flipped", np.zeros(T, bool))
        put("collision/outside_geofence", np.zeros(T, bool))
        put("collision/physical", np.zeros(T, bool))
        put("collision/stuck", np.zeros(T, bool))
        put("commands/angular_velocity", dr.cmd[:, 1].astype(np.float64))
        put("commands/linear_velocity", dr.cmd[:, 0].astype(np.float64))
        put("gps/altitude", alt0 + np.asarray(gz, np.float64))
        put("gps/is_fixed", np.ones(T, bool))
        put("gps/latlong", np.stack([lat, lon], 1))
        put("gps/velocity", np.stack([ve, vn, np.gradient(np.asarray(gz, np.float64)) * P["rate"]], 1))
        put("images/rgb_left", fixed(left))
        if right:
            put("images/rgb_right", fixed(right))
        put("images/thermal", thermal)
        put("imu/angular_velocity", gyro)
        put("imu/linear_acceleration", acc)
        put("jackal/angular_velocity", w.astype(np.float64))
        put("jackal/imu/angular_velocity", gyro)
        put("jackal/imu/linear_acceleration", acc)
        put("jackal/linear_velocity", v.astype(np.float64))
        put("jackal/position", np.stack([dr.pose[:, 0], dr.pose[:, 1], np.asarray(gz, np.float64)], 1))
        put("jackal/yaw", yaw.astype(np.float64))
        put("lidar", lidar)
    return rays


# ----------------------------------------------------------------------------- KITTI


def kitti_cam0_mount(cam) -> np.ndarray:
    """Robot-from-cam0 (4x4): the KITTI base sits on the road under camera 0 (the poses' camera),
    so cam0 keeps the source camera's height and orientation with no horizontal offset.
    ``cam``: a Camera or a :class:`RayGrid`."""
    M = cam.mount if isinstance(cam, RayGrid) else cam.mount.numpy()
    M = np.array(M, np.float64)
    M[0, 3] = M[1, 3] = 0.0
    return M


def _write_kitti(world: World, dr, cam, poses4, depth, work: Path, source: str, episode: int, velodyne: bool):
    seq = work / source
    (seq / "image_2").mkdir(parents=True, exist_ok=True)
    if velodyne:
        (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    rays = 0
    n_valid = cam.n_valid
    M0 = kitti_cam0_mount(cam)
    Tr = np.vstack([np.array(KITTI_00_CALIB["Tr"]).reshape(3, 4), [0, 0, 0, 1]])
    el = np.radians(VELO_ELEVATIONS_DEG)[:, None]
    az = (np.arange(VELO_AZIMUTHS) * (2 * math.pi / VELO_AZIMUTHS))[None, :]
    vd = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], -1).reshape(-1, 3)
    refl_table = np.clip(0.15 + 0.7 * tx.BASE_RGB.mean(1), 0, 1).astype(np.float32)
    cams0 = []
    for i, (x, y, z, yaw) in enumerate(poses4):
        rgb, zz = world.render(cam, (x, y, z, yaw))
        depth[i] = zz
        _png(seq / "image_2" / f"{i:06d}.png", rgb)
        rays += n_valid
        C = base_matrix(x, y, z, yaw) @ M0
        cams0.append(C)
        if velodyne:
            V = C @ Tr  # world-from-velodyne: Tr maps velodyne points into cam0
            dirs = (vd @ V[:3, :3].T).astype(np.float32)
            t, tri, _n = world.cast(V[:3, 3].astype(np.float32), dirs)
            keep = np.flatnonzero(np.isfinite(t) & (t <= VELO_RANGE))
            pts = np.empty((len(keep), 4), np.float32)
            pts[:, :3] = vd[keep] * t[keep, None]
            pts[:, 3] = refl_table[world.tri_material[tri[keep]]]
            (seq / "velodyne" / f"{i:06d}.bin").write_bytes(pts.astype("<f4").tobytes())
            rays += len(vd)
    R0, t0 = cams0[0][:3, :3], cams0[0][:3, 3]
    inv0 = np.eye(4)  # rigid inverse: R^T, -R^T t
    inv0[:3, :3] = R0.T
    inv0[:3, 3] = -(R0.T @ t0)
    lines = []
    for C in cams0:
        rel = inv0 @ C
        lines.append(" ".join(f"{v:e}" for v in rel[:3, :4].ravel()))
    poses_dir = work / "poses"
    poses_dir.mkdir(parents=True, exist_ok=True)
    (poses_dir / f"{episode:02d}.txt").write_text("\n".join(lines) + "\n")
    calib = [f"{k}: " + " ".join(f"{v:.12e}" for v in KITTI_00_CALIB[k]) for k in ("P0", "P1", "P2", "P3", "Tr")]
    (seq / "calib.txt").write_text("\n".join(calib) + "\n")
    (seq / "times.txt").write_text("".join(f"{t:e}\n" for t in dr.time))
    return rays


def kitti_planar_from_pose_line(line: str) -> np.ndarray:
    """[x, y, yaw] of the car from one poses/XX.txt line (datasets.md's derivation)."""
    m = np.array([float(v) for v in line.split()]).reshape(3, 4)
    return np.array([m[2, 3], -m[0, 3], math.atan2(-m[0, 2], m[2, 2])])
