"""Ingest of the synthetic datasets (``exaug synth``): counts, poses, velocities, intrinsics and
true depth agree with the native files and with the ground truth written beside them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from exaug.pipeline.manifests import default_source_camera, default_source_robot
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import stage_from_args

synth = pytest.importorskip("exaug.stages.synth")

FRAMES = 6
RATES = {"gs": 3.0, "recon": 4.0, "kitti": None}


@pytest.fixture(scope="module", params=["gs", "gs_both", "recon", "kitti"])
def ingested(request, tmp_path_factory):
    """(kind, raw folder, native camera, outcome, store); ``gs`` keeps the front lens, ``gs_both``
    (the default) both lenses side by side."""
    kind = request.param.split("_")[0]
    tmp = tmp_path_factory.mktemp(f"synth_{request.param}")
    src = tmp / "raw" / kind
    st = synth.SynthStage(src, params={"stereo": False, "velodyne": False},
                          config={"dataset": kind, "seed": 0, "episodes": 1, "frames": FRAMES})
    run_stage(st, progress=False)
    camera = default_source_camera(kind)
    options = {"lens": "front"} if request.param == "gs" else None
    stage = stage_from_args(kind, src, tmp / "episodes" / f"{kind}.zarr", camera, default_source_robot(kind),
                            RATES[kind], name=kind, params={"min_episode_frames": 2}, options=options)
    outcome = run_stage(stage, progress=False)
    return request.param, src, camera, outcome, EpisodeStore(stage.out)


def test_counts_and_truth_links(ingested):
    kind, src, _camera, outcome, s = ingested
    truth = json.loads((src / "_truth" / "truth.json").read_text())
    c = outcome.report["counts"]
    assert c["frames_in"] == sum(e["frames"] for e in truth["episodes"])
    assert c["frames_in"] == c["frames_out"] + c["frames_skipped"]
    assert c["frames_bad"] == 0 and s.n_frames == c["frames_out"] > 0
    assert s.attrs["truth"] == "../raw/" + kind.split("_")[0] + "/_truth"
    assert [e["truth_id"] for e in s.attrs["episodes"]] == [truth["episodes"][0]["id"]] * s.n_episodes


def test_poses_match_truth_and_turn_left_positive(ingested):
    kind, src, _camera, _outcome, s = ingested
    truth = json.loads((src / "_truth" / "truth.json").read_text())
    ep = truth["episodes"][0]
    poses = np.load(src / "_truth" / ep["id"] / "poses.npy")
    sf = s.data["source_frame"][:]
    pose = s.data["pose"][:]
    if kind == "kitti":
        T = np.loadtxt(src / "poses" / (ep["source"].split("/")[-1] + ".txt")).reshape(-1, 3, 4)
        native = np.stack([T[:, 2, 3], -T[:, 0, 3], np.arctan2(-T[:, 0, 2], T[:, 2, 2])], axis=1)
        np.testing.assert_allclose(pose, native[sf], atol=1e-6, rtol=0)
        np.testing.assert_allclose(pose, poses[sf], atol=1e-4)  # %e pose lines carry 7 digits
    else:
        np.testing.assert_allclose(pose, poses[sf], atol=1e-6, rtol=0)
    # The robot drives forward along its heading, and where the path bends left the yaw grows.
    d = np.diff(pose[:, :2], axis=0)
    moving = np.hypot(d[:, 0], d[:, 1]) > 1e-3
    along = d[:, 0] * np.cos(pose[:-1, 2]) + d[:, 1] * np.sin(pose[:-1, 2])
    assert np.all(along[moving] > 0)
    bend = d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0]
    dyaw = np.angle(np.exp(1j * (pose[2:, 2] - pose[1:-1, 2])))
    strong = moving[:-1] & moving[1:] & (np.abs(bend) > 1e-4)
    assert np.all(np.sign(bend[strong]) == np.sign(dyaw[strong]))


def test_velocities(ingested):
    kind, src, _camera, _outcome, s = ingested
    vel, pose, t = s.data["vel"][:], s.data["pose"][:], s.data["time"][:]
    if kind == "recon":
        import h5py

        rel = s.attrs["episodes"][0]["source"]
        with h5py.File(src / rel, "r") as f:
            v = np.ravel(f["jackal/linear_velocity"][()])
            w = np.ravel(f["jackal/angular_velocity"][()])
        sf = s.data["source_frame"][:]
        np.testing.assert_allclose(vel, np.stack([v, w], 1)[sf], atol=1e-12)
    else:
        a, b = s.episode_bounds(0)
        d = np.diff(pose[a:b, :2], axis=0)
        fwd = d[:, 0] * np.cos(pose[a:b - 1, 2]) + d[:, 1] * np.sin(pose[a:b - 1, 2])
        np.testing.assert_allclose(vel[a:b - 1, 0], fwd / np.diff(t[a:b]), rtol=1e-9, atol=1e-9)
        dyaw = np.angle(np.exp(1j * np.diff(pose[a:b, 2])))
        np.testing.assert_allclose(vel[a:b - 1, 1], dyaw / np.diff(t[a:b]), rtol=1e-9, atol=1e-9)
    assert np.median(vel[:, 0]) > 0


def test_intrinsics_follow_the_documented_steps(ingested):
    kind, _src, camera, _outcome, s = ingested
    c = s.attrs["camera"]
    if kind == "gs_both":
        # two lenses side by side: the front one as below, the rear crop at (691, 41) turned
        # counter-clockwise, 416 px to the right; both upright (no roll left)
        assert (c["width"], c["height"]) == (832, 128) == tuple(s.attrs["working_size"])
        assert c["model"] == "dual_fisheye" and c["lens_roll"] == 0.0 and c["lens_roll_rear"] == 0.0
        assert c["fx"] == pytest.approx(camera["fy"] * 416 / 560)
        assert c["cx"] == pytest.approx((559 - (camera["cy"] - 41) + 0.5) * 416 / 560 - 0.5)
        assert c["cx_rear"] == pytest.approx(416 + ((camera["cy_rear"] - 41) + 0.5) * 416 / 560 - 0.5)
        assert c["cy_rear"] == pytest.approx((559 - (camera["cx_rear"] - 691) + 0.5) * 128 / 560 - 0.5)
        return
    assert (c["width"], c["height"]) == (416, 128) == tuple(s.attrs["working_size"])
    if kind == "gs":
        # front lens, 560 crop at (30, 41), a clockwise quarter turn, then 560x560 -> 416x128
        assert s.attrs["image_kind"] == "raw_dual"
        assert c["fx"] == pytest.approx(camera["fy"] * 416 / 560)
        assert c["cx"] == pytest.approx((559 - (camera["cy"] - 41) + 0.5) * 416 / 560 - 0.5)
        assert c["cy"] == pytest.approx((camera["cx"] - 30 + 0.5) * 128 / 560 - 0.5)
    else:
        W, H = camera["width"], camera["height"]
        assert c["fx"] == pytest.approx(camera["fx"] * 416 / W)
        assert c["fy"] == pytest.approx(camera["fy"] * 128 / H)
        assert c["cx"] == pytest.approx((camera["cx"] + 0.5) * 416 / W - 0.5)
        assert c["cy"] == pytest.approx((camera["cy"] + 0.5) * 128 / H - 0.5, abs=1e-6)
    assert c["mount"]["xyz"][2] == pytest.approx(camera["mount"]["xyz"][2], abs=0.01)


def test_true_depth_is_aligned(ingested):
    kind, src, camera, _outcome, s = ingested
    assert s.has_depth_true
    ep = s.attrs["episodes"][0]
    depth = np.load(src / "_truth" / ep["truth_id"] / "depth.npy", mmap_mode="r")
    k = int(s.data["source_frame"][0])
    d = s.depth_true(0)
    if kind.startswith("gs"):
        W = H = 560
        u = np.floor((np.arange(416) + 0.5) * W / 416).astype(int)
        v = np.floor((np.arange(128) + 0.5) * H / 128).astype(int)
        # rotated (u, v) comes from crop (v, 559 - u), i.e. raw (30 + v, 41 + 559 - u)
        raw = np.asarray(depth[k], np.float32)
        expect = raw[41 + 559 - u[None, :], 30 + v[:, None]]
        if kind == "gs_both":  # the rear crop turned counter-clockwise: (u, v) from crop (559 - v, u)
            expect = np.concatenate([expect, raw[41 + u[None, :], 691 + 559 - v[:, None]]], axis=1)
    else:
        Wn, Hn = camera["width"], camera["height"]
        u = np.floor((np.arange(416) + 0.5) * Wn / 416).astype(int)
        v = np.floor((np.arange(128) + 0.5) * Hn / 128).astype(int)
        expect = np.asarray(depth[k], np.float32)[v[:, None], u[None, :]]
    np.testing.assert_array_equal(np.isnan(d), np.isnan(expect))
    np.testing.assert_array_equal(d[~np.isnan(d)], expect[~np.isnan(expect)])
    assert math.isfinite(float(np.nanmedian(d)))


def test_true_depth_and_odometry_warp_a_neighbour_onto_the_frame(ingested):
    """The convention chain depth-train rests on (ingested poses, camera mount, working-size
    camera, odometry_camera_motion, reproject): warping frame t+2 into frame t through the
    true depth and the odometry reproduces frame t much better than not warping it.

    Planar odometry has no heave: the camera rides the terrain (RECON's is not flat), so the
    true ground height change is added here, as depth-train's residual pose net learns to."""
    import torch

    from exaug.depthnet.camera import FixedCamera, odometry_camera_motion
    from exaug.depthnet.losses import photometric_error, reproject
    from exaug.pipeline.cameras import Camera

    kind, src_dir, _camera, _outcome, s = ingested
    t, src = 1, 3
    rgb_all = torch.from_numpy(np.asarray(s.data["rgb"][[t, src]])).permute(0, 3, 1, 2).float() / 255
    depth_all = np.nan_to_num(np.asarray(s.depth_true(t), np.float32), nan=1e3)  # sky: at infinity
    pose = np.asarray(s.data["pose"][:], np.float64)
    ground = np.load(src_dir / "_truth" / s.attrs["episodes"][0]["truth_id"] / "ground_z.npy")
    sf = s.data["source_frame"][:]
    views = [(s.attrs["camera"], slice(None))]
    if kind == "gs_both":  # each lens image on its own, through its lens of the dual camera
        dual = s.camera()
        views = [(dual.lens(which).crop(u0, 0, 416, 128).to_manifest(), slice(u0, u0 + 416))
                 for which, u0 in (("front", 0), ("rear", 416))]
    for cam, cols in views:
        rgb, depth = rgb_all[..., cols], depth_all[:, cols]
        T = torch.from_numpy(odometry_camera_motion(pose[[t]], pose[[src]], cam.get("mount"))).float()
        # the camera rides the ground up by dz: points move by -dz along the robot's z, in optical axes
        dz = float(ground[sf[src]] - ground[sf[t]])
        T[0, :3, 3] -= dz * Camera.from_manifest(cam).optical_from_robot[:3, 2].float()
        fixed = FixedCamera(cam, *rgb.shape[2:])
        warped, valid = reproject(rgb[1:], torch.from_numpy(depth)[None, None], T, fixed)
        inv_warped, _ = reproject(rgb[1:], torch.from_numpy(depth)[None, None], torch.linalg.inv(T), fixed)
        m = valid[0, 0]
        assert m.float().mean() > 0.3
        err = lambda x, rgb=rgb, m=m: float(photometric_error(x, rgb[:1])[0, 0][m].mean())  # noqa: E731
        assert err(warped) < 0.7 * err(rgb[1:])
        assert err(warped) < 0.7 * err(inv_warped)  # the motion's direction matters, not just smoothing


def test_both_lenses_fill_most_of_the_evaluation_camera_where_the_front_lens_fills_half(ingested):
    """The fidelity table's coverage of the Vizbot's spherical camera (its lens pixels that renders
    from true depth fill): about half from the front lens alone, nearly all from both lenses; the
    rest is the band within 10 deg of the lenses' common plane that no lens gives."""
    from exaug.pipeline.manifests import EVAL_CAMERA, shipped_manifest
    from exaug.stages.fidelity import fidelity_table

    kind, _src, _camera, _outcome, s = ingested
    if not kind.startswith("gs"):
        pytest.skip("a spherical camera's coverage from GS's lenses")
    rows, _md = fidelity_table([s.path], [shipped_manifest("cameras", EVAL_CAMERA)], frames=1, methods=("paper",))
    coverage = rows[0]["coverage"]
    assert (coverage < 0.62) if kind == "gs" else (coverage > 0.8), (kind, coverage)
