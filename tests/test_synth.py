"""exaug synth: native formats a real reader accepts, ground truth that matches the world, determinism.

Frame counts are tiny (2-3 frames per episode): the worlds are full size, only the
recordings are short.  Trajectory tests drive 40 frames without rendering.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import re
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from exaug.pipeline.cameras import Camera
from exaug.pipeline.errors import InputError
from exaug.pipeline.runner import run_stage
from exaug.stages.synth import SynthStage, synth_cmd
from exaug.synth import load_truth, load_world
from exaug.synth.generators import first_turn_sign, generate, world_params
from exaug.synth.writers import kitti_planar_from_pose_line


def _synth(out: Path, dataset: str, episodes: int, frames: int, **params) -> Path:
    st = SynthStage(out, params=params, config={"dataset": dataset, "seed": 0, "episodes": episodes,
                                                "frames": frames})
    run_stage(st, progress=False)
    return out


@pytest.fixture(scope="module")
def gs(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("gs") / "gs", "gs", 1, 2)


@pytest.fixture(scope="module")
def recon(tmp_path_factory):
    out = tmp_path_factory.mktemp("recon") / "recon"
    res = CliRunner().invoke(synth_cmd, ["--dataset", "recon", "--out", str(out), "--episodes", "2", "--frames", "3"])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("kitti") / "kitti", "kitti", 1, 3)


def _digest_tree(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name not in ("_stage.json", "_files.json")}


# ----------------------------------------------------------------------------- formats


def test_gs_is_a_gnm_trajectory_of_raw_theta_frames(gs):
    trajs = [p for p in gs.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))]
    assert len(trajs) == 1
    t = trajs[0]
    with open(t / "traj_data.pkl", "rb") as fh:
        d = pickle.load(fh)
    assert d["position"].dtype == np.float64 and d["position"].shape == (2, 2)
    assert d["yaw"].dtype == np.float64 and d["yaw"].shape == (2,)
    assert sorted(p.name for p in t.glob("*.jpg")) == ["0.jpg", "1.jpg"]
    img = cv2.imread(str(t / "0.jpg"))
    assert img.shape == (720, 1280, 3)
    # Lens circles where the official crop expects them: lit inside, black outside.
    assert img[321, 310].max() > 30 and img[321, 971].max() > 30
    assert img[321, 310 + 270].max() > 20 and img[321, 971 - 270].max() > 20
    for v, u in ((5, 5), (321, 640), (715, 1275), (321, 310 + 305), (30, 310)):
        assert img[v, u].max() < 25, (u, v)
    truth = load_truth(gs)
    assert truth["dataset"] == "gs" and truth["episodes"] == [{"id": "ep000", "source": t.name, "frames": 2}]
    assert np.array_equal(np.load(gs / "_truth/ep000/poses.npy")[:, :2], d["position"])


RECON_KEYS = {
    "images/rgb_left": None, "images/rgb_right": None, "images/thermal": (3, 32, 32),
    "jackal/position": (3, 3), "jackal/yaw": (3,), "jackal/linear_velocity": (3,), "jackal/angular_velocity": (3,),
    "jackal/imu/linear_acceleration": (3, 3), "jackal/imu/angular_velocity": (3, 3),
    "commands/linear_velocity": (3,), "commands/angular_velocity": (3,),
    "gps/latlong": (3, 2), "gps/altitude": (3,), "gps/velocity": (3, 3), "gps/is_fixed": (3,),
    "lidar": (3, 360), "android/illuminance": (3,),
}


def test_recon_hdf5_has_the_release_keys_and_dtypes(recon):
    files = sorted((recon / "recon_release").glob("*.hdf5"))
    assert len(files) == 2
    for f in files:
        assert re.fullmatch(r"jackal_\d{4}-\d{2}-\d{2}-\d{2}-\d{2}-\d{2}_\d+_r\d{2}\.hdf5", f.name), f.name
    with h5py.File(files[0], "r") as h:
        for key, shape in RECON_KEYS.items():
            assert key in h, key
            if shape is not None:
                assert h[key].shape == shape, key
        for key in ("any", "physical", "close", "flipped", "stuck", "outside_geofence"):
            assert h[f"collision/{key}"].dtype == np.bool_ and h[f"collision/{key}"].shape == (3,)
        for key in ("jackal/position", "jackal/yaw", "jackal/linear_velocity", "commands/linear_velocity", "lidar"):
            assert h[key].dtype == np.float64, key
        rgb = h["images/rgb_left"]
        assert rgb.dtype.kind == "S" and rgb.shape == (3,)
        for blob in rgb[:]:
            img = cv2.imdecode(np.frombuffer(blob.rstrip(b"\0"), np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (480, 640, 3)
        lidar = h["lidar"][:]
        assert np.isfinite(lidar).any() and (lidar[np.isfinite(lidar)] > 0).all()
        pos, yaw = h["jackal/position"][:], h["jackal/yaw"][:]
        # RECON speeds: ~1 m/s at 4 Hz -> ~0.25 m between frames; velocities agree with the poses.
        step = np.linalg.norm(np.diff(pos[:, :2], axis=0), axis=1)
        assert np.all((step > 0.12) & (step < 0.35))
        assert np.allclose(h["jackal/linear_velocity"][1], np.linalg.norm(pos[2, :2] - pos[0, :2]) * 4.0 / 2, rtol=0.02)
    truth = load_truth(recon)
    ep = truth["episodes"][0]
    assert ep["source"] == "recon_release/" + files[0].name
    poses = np.load(recon / "_truth" / ep["id"] / "poses.npy")
    assert np.array_equal(poses[:, :2], pos[:, :2]) and np.array_equal(poses[:, 2], yaw)
    assert np.array_equal(np.load(recon / "_truth" / ep["id"] / "ground_z.npy"), pos[:, 2])


def test_kitti_sequence_files_parse_like_the_devkit(kitti):
    seq = kitti / "sequences" / "00"
    pngs = sorted((seq / "image_2").glob("*.png"))
    assert [p.name for p in pngs] == ["000000.png", "000001.png", "000002.png"]
    assert cv2.imread(str(pngs[0])).shape == (376, 1241, 3)
    calib = {}
    for line in (seq / "calib.txt").read_text().splitlines():
        k, v = line.split(":", 1)
        calib[k] = np.array([float(x) for x in v.split()])
        assert re.fullmatch(r"(-?\d\.\d{12}e[+-]\d\d ?){12}", v.strip() + " ") or len(calib[k]) == 12
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"] and all(len(v) == 12 for v in calib.values())
    P2 = calib["P2"].reshape(3, 4)
    assert P2[0, 0] == pytest.approx(718.856) and P2[0, 3] / P2[0, 0] == pytest.approx(0.0631, abs=1e-3)
    times = [float(x) for x in (seq / "times.txt").read_text().split()]
    assert times == pytest.approx([0.0, 0.1, 0.2])
    lines = (kitti / "poses" / "00.txt").read_text().splitlines()
    assert len(lines) == 3 and all(len(line.split()) == 12 for line in lines)
    assert np.allclose(np.array(lines[0].split(), float).reshape(3, 4), np.eye(4)[:3], atol=1e-9)
    planar = np.stack([kitti_planar_from_pose_line(line) for line in lines])
    truth_poses = np.load(kitti / "_truth/ep000/poses.npy")
    assert np.allclose(planar, truth_poses, atol=1e-5)
    assert planar[2, 0] > 1.0  # a car moves metres per frame at 10 Hz
    scan = np.fromfile(seq / "velodyne" / "000000.bin", dtype="<f4")
    assert scan.size % 4 == 0 and scan.size > 4 * 10000
    pts = scan.reshape(-1, 4)
    # Road hits of the lowest beams lie ~1.7 m below the velodyne (cam0 at 1.65 m, Tr's offset).
    assert np.percentile(pts[:, 2], 5) == pytest.approx(-1.70, abs=0.1)
    assert load_truth(kitti)["episodes"] == [{"id": "ep000", "source": "sequences/00", "frames": 3}]


# ----------------------------------------------------------------------------- truth


def test_truth_depth_matches_an_independent_ray_cast_of_the_mesh(kitti):
    import open3d as o3d

    truth = load_truth(kitti)
    cam = Camera.from_manifest(truth["camera"])
    depth = np.load(kitti / "_truth/ep000/depth.npy")
    assert depth.dtype == np.float16 and depth.shape == (3, 376, 1241)
    pose = np.load(kitti / "_truth/ep000/poses.npy")[1]
    gz = np.load(kitti / "_truth/ep000/ground_z.npy")[1]
    mesh = o3d.io.read_triangle_mesh(str(kitti / "_truth/ep000/world.ply"))
    assert mesh.has_vertex_colors() and len(mesh.triangles) > 1000
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    rng = np.random.default_rng(0)
    uv = np.stack([rng.integers(0, 1241, 400), rng.integers(0, 376, 400)], 1).astype(np.float64)
    rays, ok = cam.unproject(uv)
    rays = rays.numpy()
    c, s = math.cos(pose[2]), math.sin(pose[2])
    base = np.array([[c, -s, 0, pose[0]], [s, c, 0, pose[1]], [0, 0, 1, gz], [0, 0, 0, 1.0]])
    T = base @ cam.mount.numpy()
    d = rays @ T[:3, :3].T
    o = np.broadcast_to(T[:3, 3], d.shape)
    t = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))["t_hit"].numpy()
    z = t * rays[:, 2]
    stored = depth[1][uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
    hit = np.isfinite(z)
    assert hit.sum() > 200 and np.array_equal(np.isfinite(stored), hit)
    assert np.allclose(stored[hit], z[hit], rtol=2e-3, atol=1e-3)


def test_load_world_renders_the_recorded_view_again(recon):
    truth = load_truth(recon)
    ep = truth["episodes"][1]
    world = load_world(recon, ep["id"])
    cam = Camera.from_manifest(truth["camera"])
    pose = np.load(recon / "_truth" / ep["id"] / "poses.npy")[2]
    rgb, z = world.render(cam, pose)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8 and z.dtype == np.float32
    stored = np.load(recon / "_truth" / ep["id"] / "depth.npy")[2]
    fin = np.isfinite(stored)
    assert np.array_equal(fin, np.isfinite(z))
    assert np.allclose(z[fin], stored[fin].astype(np.float32), rtol=1e-3)
    with h5py.File(recon / ep["source"], "r") as h:
        jpg = cv2.imdecode(np.frombuffer(h["images/rgb_left"][2].rstrip(b"\0"), np.uint8), cv2.IMREAD_COLOR)
    assert np.abs(jpg[:, :, ::-1].astype(int) - rgb.astype(int)).mean() < 6.0  # JPEG loss only
    assert len(world.mesh.triangles) == len(world.triangles)
    with pytest.raises(InputError, match="ep999"):
        load_world(recon, "ep999")


# ----------------------------------------------------------------------------- drives


@pytest.mark.parametrize("kind", ["gs", "recon", "kitti"])
def test_recorded_drive_is_collision_free_against_the_mesh(kind):
    import open3d as o3d

    P = world_params(kind, 40)
    world, dr = generate(kind, 0, 1, P)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(world.mesh))
    xy = dr.dense[::4, :2]
    gz = world.ground_z(xy)
    r = P["radius"]
    for h in (r + 0.05, P["height"]):  # above the floor's own distance, up to the robot's top
        q = np.concatenate([xy, (gz + h)[:, None]], 1).astype(np.float32)
        dist = scene.compute_distance(o3d.core.Tensor(q)).numpy()
        assert dist.min() >= r, (kind, h, float(dist.min()))
    # measured velocities within the robot's limits, and moving
    assert np.all(np.abs(dr.vel[:, 1]) <= P["w_max"] + 1e-6) and np.all(dr.vel[:, 0] > 0)
    assert np.all(dr.vel[:, 0] <= P["v_max"] * 1.05)


@pytest.mark.parametrize("kind", ["gs", "recon", "kitti"])
def test_first_turn_direction_shows_in_the_yaw(kind):
    for episode in (0, 1):
        sign = first_turn_sign(0, episode)
        world, dr = generate(kind, 0, episode, world_params(kind, 40))
        s0, s1, ang = world.info["turns"][0]
        assert np.sign(ang) == sign
        # distance travelled per frame, to find the frames inside the first arc
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dr.pose[:, :2], axis=0), axis=1))])
        inside = np.flatnonzero((s >= s0) & (s <= s1))
        assert len(inside) >= 3, (kind, episode)
        yaw = np.unwrap(dr.pose[inside, 2])
        assert np.all(np.diff(yaw) * sign > 0), (kind, episode, yaw)
        assert np.all(dr.vel[inside[1:-1], 1] * sign > 0)


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_bytes(recon, gs, kitti, tmp_path):
    again = _synth(tmp_path / "recon", "recon", 2, 3)
    assert _digest_tree(again) == _digest_tree(recon)
    # One episode of each other format regenerated in isolation gives the same files too.
    for src, kind, frames in ((gs, "gs", 2), (kitti, "kitti", 3)):
        st = SynthStage(tmp_path / kind, config={"dataset": kind, "seed": 0, "episodes": 1, "frames": frames})
        work = tmp_path / f"work-{kind}"
        work.mkdir()
        st.process("episode-0000", work)
        got = _digest_tree(work)
        want = {k: v for k, v in _digest_tree(src).items() if k != "_truth/truth.json"}
        assert got == want, kind


def test_bad_config_is_a_clear_manifest_error(tmp_path):
    from exaug.pipeline.manifests import ManifestError

    with pytest.raises(ManifestError, match="synth.dataset"):
        SynthStage(tmp_path / "x", config={"dataset": "nuscenes"})
    with pytest.raises(ManifestError, match="synth.frames"):
        SynthStage(tmp_path / "x", config={"dataset": "gs", "frames": 0})
    res = CliRunner().invoke(synth_cmd, ["--dataset", "gs", "--out", str(tmp_path / "y"), "--frames", "0"])
    assert res.exit_code == 2


def test_truth_json_contract(gs, recon, kitti):
    for d, kind in ((gs, "gs"), (recon, "recon"), (kitti, "kitti")):
        truth = json.loads((d / "_truth" / "truth.json").read_text())
        assert truth["dataset"] == kind and truth["seed"] == 0
        Camera.from_manifest(truth["camera"])
        for ep in truth["episodes"]:
            e = d / "_truth" / ep["id"]
            for name in ("depth.npy", "poses.npy", "ground_z.npy", "world.ply", "world.json"):
                assert (e / name).is_file(), (kind, name)
            assert (d / ep["source"]).exists()
            assert np.load(e / "poses.npy").shape == (ep["frames"], 3)
            assert np.load(e / "ground_z.npy").shape == (ep["frames"],)


def test_a_world_without_a_collision_free_drive_is_drawn_again_and_regenerates_from_its_record():
    from exaug.pipeline.manifests import load_robot, shipped_manifest
    from exaug.synth.generators import build_world, generate, world_params

    vizbot = load_robot(shipped_manifest("robots", "vizbot.yaml"))
    P = world_params("recon", 40, vizbot, 6.0)
    # RECON seed 100 episode 5's first layout leaves the 0.35 m Vizbot no drive (0.359 m < r + 0.02)
    world, dr = generate("recon", 100, 5, P)
    assert world.info["world_redraw"] >= 1 and world.info["min_clearance_m"] >= vizbot["radius"] + 0.02
    again, _ = build_world("recon", 100, 5, world.params)  # what load_world does with world.json's params
    assert np.array_equal(again.vertices, world.vertices) and np.array_equal(again.triangles, world.triangles)
    # a world that had a drive keeps its first draw
    first, _ = generate("recon", 100, 4, P)
    assert "world_redraw" not in first.info and "world_redraw" not in first.params
