"""Ingest of spec-built fixtures: what lands in the episode store is the source, converted as documented."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fixtures_formats import (
    KITTI_00_CALIB,
    KITTI_00_CX,
    KITTI_00_CY,
    KITTI_00_FX,
    level,
    theta_raw_frame,
    write_gnm_traj,
    write_kitti,
    write_recon,
    write_splits,
    write_truth,
)

from exaug.pipeline.errors import StoreError
from exaug.pipeline.manifests import validate_camera, validate_robot
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import stage_from_args

ROBOT = validate_robot({"radius": 0.2, "v_max": 1.0, "w_max": 1.5})
CAR = validate_robot({"radius": 0.9, "v_max": 12.0, "w_max": 0.6})


def kitti_camera(size=(1241, 376)):
    return validate_camera({"model": "pinhole", "width": size[0], "height": size[1], "fx": KITTI_00_FX,
                            "fy": KITTI_00_FX, "cx": KITTI_00_CX, "cy": KITTI_00_CY,
                            "mount": {"xyz": [0.0, 0.0, 1.65], "rpy": [0.0, 0.0, 0.0]}})


def small_camera(w, h, model="kannala_brandt"):
    return validate_camera({"model": model, "width": w, "height": h, "fx": w * 0.42, "fy": w * 0.42,
                            "cx": w / 2, "cy": h / 2, "mount": {"xyz": [0.45, 0.0, 0.95], "rpy": [0, 0, 0]}})


THETA = {"model": "dual_fisheye", "width": 1280, "height": 720, "fx": 185.0, "fy": 185.0, "cx": 310.0, "cy": 321.0,
         "cx_rear": 971.0, "cy_rear": 321.0, "lens_roll": math.pi / 2, "lens_radius": 290.0,
         "mount": {"xyz": [0.0, 0.0, 0.46], "rpy": [0.0, 0.0, 0.0]}}


def ingest(fmt, src, out, camera, robot=ROBOT, rate=None, options=None, **params):
    params.setdefault("min_episode_frames", 2)
    st = stage_from_args(fmt, src, out, camera, robot, rate, options=options, params=params)
    return run_stage(st, progress=False), EpisodeStore(out)


def parsed_kitti_planar(pose_file):
    T = np.loadtxt(pose_file).reshape(-1, 3, 4)
    return np.stack([T[:, 2, 3], -T[:, 0, 3], np.arctan2(-T[:, 0, 2], T[:, 2, 2])], axis=1)


def assert_frames_match_levels(store):
    """Frame i of the store shows source frame source_frame[i] (its brightness says which)."""
    sf = store.data["source_frame"][:]
    for i in range(store.n_frames):
        assert abs(store.rgb(i).mean() - level(int(sf[i]))) < 4, (i, sf[i])


# ----------------------------------------------------------------------------
# KITTI


def test_kitti_seq00_left_turn_poses_times_velocities_and_camera(tmp_path):
    fx = write_kitti(tmp_path / "kitti", frames=10, speed=5.0, yaw_rate=0.2)
    outcome, s = ingest("kitti", tmp_path / "kitti", tmp_path / "k.zarr", kitti_camera(), robot=CAR)
    assert s.n_frames == 10 and s.n_episodes == 1
    pose = s.data["pose"][:]
    # The documented conversion of the %e pose lines, to 1e-6.
    np.testing.assert_allclose(pose, parsed_kitti_planar(fx["pose_file"]), atol=1e-6, rtol=0)
    np.testing.assert_allclose(pose, fx["pose"], atol=2e-5)  # and the trajectory that was written
    # A left turn in the source is a positive yaw change and a drift to the left (+y).
    assert np.all(np.diff(pose[:, 2]) > 0) and pose[-1, 1] > 0
    np.testing.assert_allclose(s.data["time"][:], np.loadtxt(fx["seq_dir"] / "times.txt"), atol=1e-12)
    vel = s.data["vel"][:]
    assert np.all(np.abs(vel[:, 0] - 5.0) < 0.01) and np.all(np.abs(vel[:, 1] - 0.2) < 1e-3)
    assert np.all(np.isnan(s.data["cmd"][:])) and not s.data["collision"][:].any()
    assert s.attrs["rate"] == pytest.approx(1 / 0.1036224, rel=1e-4)
    # Intrinsics: P2's, rescaled with the resize (pixel centres at integers).
    cam = s.attrs["camera"]
    assert (cam["width"], cam["height"]) == (416, 128) and cam["model"] == "pinhole"
    assert cam["fx"] == pytest.approx(KITTI_00_FX * 416 / 1241)
    assert cam["fy"] == pytest.approx(KITTI_00_FX * 128 / 376)
    assert cam["cx"] == pytest.approx((KITTI_00_CX + 0.5) * 416 / 1241 - 0.5)
    assert cam["cy"] == pytest.approx((KITTI_00_CY + 0.5) * 128 / 376 - 0.5)
    # cam2's offset from camera 0 (P2 = K [I | t]) is part of the mount: ~6 cm to the left.
    P2 = np.array(KITTI_00_CALIB.splitlines()[2].split()[1:], float).reshape(3, 4)
    t = np.linalg.solve(P2[:, :3], P2[:, 3])
    np.testing.assert_allclose(cam["mount"]["xyz"], [-t[2], t[0], 1.65 + t[1]], atol=1e-9)
    assert 0.055 < cam["mount"]["xyz"][1] < 0.065
    assert_frames_match_levels(s)
    assert s.attrs["episodes"][0]["source"] == "sequences/00"


def test_kitti_refuses_sequences_without_poses(tmp_path):
    write_kitti(tmp_path / "kitti", seq="00", frames=4, size=(124, 38))
    write_kitti(tmp_path / "kitti", seq="11", frames=4, size=(124, 38), with_poses=False)
    outcome, s = ingest("kitti", tmp_path / "kitti", tmp_path / "k.zarr", kitti_camera((124, 38)), robot=CAR)
    assert [e["source"] for e in s.attrs["episodes"]] == ["sequences/00"]
    assert outcome.report["refused"][0]["file"] == "sequences/11"
    assert "poses" in outcome.report["refused"][0]["reason"]


def test_kitti_time_gap_splits_the_sequence(tmp_path):
    fx = write_kitti(tmp_path / "kitti", frames=12, size=(124, 38), speed=1.0, yaw_rate=0.0)
    times = fx["time"].copy()
    times[6:] += 2.0  # a 2 s hole in a 10 Hz recording
    (fx["seq_dir"] / "times.txt").write_text("".join(f"{t:e}\n" for t in times))
    outcome, s = ingest("kitti", tmp_path / "kitti", tmp_path / "k.zarr", kitti_camera((124, 38)), robot=CAR)
    assert s.episode_ends.tolist() == [6, 12]
    assert outcome.report["counts"]["splits_time_gap"] == 1


# ----------------------------------------------------------------------------
# RECON


def test_recon_nul_padded_jpegs_and_column_commands(tmp_path):
    fx = write_recon(tmp_path / "recon", frames=10, size=(80, 60), rate=4.0)
    cam = small_camera(80, 60)
    outcome, s = ingest("recon", tmp_path / "recon", tmp_path / "r.zarr", cam, rate=4.0)
    assert s.n_frames == 10
    np.testing.assert_allclose(s.data["pose"][:], fx["pose"], atol=1e-12)
    np.testing.assert_allclose(s.data["vel"][:], fx["vel"], atol=1e-12)  # measured, not differenced
    np.testing.assert_allclose(s.data["cmd"][:], fx["cmd"], atol=1e-12)  # (T, 1) commands accepted
    assert s.data["collision"][:].tolist() == fx["collision"].tolist()
    np.testing.assert_allclose(s.data["time"][:], np.arange(10) / 4.0)
    assert s.attrs["rate"] == 4.0
    c = s.attrs["camera"]
    assert c["fx"] == pytest.approx(cam["fx"] * 416 / 80) and c["fy"] == pytest.approx(cam["fy"] * 128 / 60)
    assert c["cx"] == pytest.approx((cam["cx"] + 0.5) * 416 / 80 - 0.5)
    assert c["mount"]["xyz"] == pytest.approx([0.45, 0.0, 0.95])
    assert_frames_match_levels(s)
    assert s.attrs["episodes"][0]["source"] == fx["rel"]
    assert s.camera().width == 416 and not s.has_depth_true
    with pytest.raises(StoreError):
        s.depth_true(0)


def test_recon_files_are_partitions_and_run_in_parallel(tmp_path):
    from exaug.pipeline.executors import LocalExecutor

    for i in range(2):
        write_recon(tmp_path / "recon", name=f"jackal_2019-08-02-16-23-3{i}_0_r0{i}", frames=6, seed=i)
    st = stage_from_args("recon", tmp_path / "recon", tmp_path / "r.zarr", small_camera(80, 60), ROBOT, 4.0,
                         params={"min_episode_frames": 2})
    assert len(st.partitions()) == 2
    outcome = run_stage(st, LocalExecutor(2), progress=False)
    s = EpisodeStore(tmp_path / "r.zarr")
    assert s.episode_ends.tolist() == [6, 12]
    assert [x["frames_in"] for x in outcome.report["sources"]] == [6, 6]


# ----------------------------------------------------------------------------
# GNM format


def test_gnm_column_yaw_splits_and_finite_difference_velocity(tmp_path):
    data = tmp_path / "scand"
    a = write_gnm_traj(data, "bag_a_0", frames=8, yaw_2d=True)
    write_gnm_traj(data, "bag_b_0", frames=6, yaw_2d=False, seed=1)
    write_gnm_traj(data, "bag_c_0", frames=5, seed=2)
    write_splits(tmp_path / "splits", "scand", train=["bag_a_0", "bag_c_0"], test=["bag_b_0"])
    cam = small_camera(64, 48, "pinhole")
    opts = {"split": "train", "split_dir": str(tmp_path / "splits")}
    st = stage_from_args("gnm", data, tmp_path / "g.zarr", cam, ROBOT, 4.0, name="scand", options=opts,
                         params={"min_episode_frames": 2})
    run_stage(st, progress=False)
    s = EpisodeStore(tmp_path / "g.zarr")
    assert [(e["source"], e["split"]) for e in s.attrs["episodes"]] == [("bag_a_0", "train"), ("bag_c_0", "train")]
    a0, a1 = s.episode_bounds(0)
    np.testing.assert_allclose(s.data["pose"][a0:a1], a["pose"], atol=1e-12)
    vel = s.data["vel"][a0:a1]
    # Finite differences of a constant-curvature arc: the chord along the heading over dt.
    dth = 0.3 / 4.0
    chord = 2 * (0.4 / 0.3) * math.sin(dth / 2)
    np.testing.assert_allclose(vel[:, 0], chord * math.cos(dth / 2) * 4.0, rtol=1e-9)
    np.testing.assert_allclose(vel[:, 1], 0.3, rtol=1e-9)
    assert_frames_match_levels(s)
    # split "all" ingests every folder and still records which list named it
    st = stage_from_args("gnm", data, tmp_path / "all.zarr", cam, ROBOT, 4.0, name="scand",
                         options={"split_dir": str(tmp_path / "splits")}, params={"min_episode_frames": 2})
    run_stage(st, progress=False)
    s = EpisodeStore(tmp_path / "all.zarr")
    assert [e["split"] for e in s.attrs["episodes"]] == ["train", "test", "train"]


def test_gnm_cleaning_backwards_jump_and_short_episodes_are_counted(tmp_path):
    data = tmp_path / "gnm"
    write_gnm_traj(data, "t0", frames=20, speed=0.4, yaw_rate=0.0)
    pkl = data / "t0" / "traj_data.pkl"
    import pickle

    d = pickle.loads(pkl.read_bytes())
    yaw0 = float(np.ravel(d["yaw"])[0])
    heading = np.array([math.cos(yaw0), math.sin(yaw0)])
    pos = d["position"]
    pos[6:8] -= heading * np.array([[0.15], [0.3]])  # frames 6 and 7 reached driving backwards
    pos[8:] -= heading * 0.3
    pos[14:] += 5.0  # an odometry jump at frame 14
    pkl.write_bytes(pickle.dumps(d))
    outcome, s = ingest("gnm", data, tmp_path / "g.zarr", small_camera(64, 48), rate=4.0, min_episode_frames=4)
    # episodes: [0, 6), [8, 14), [14, 20); frames 6, 7 dropped as backwards
    assert [(e["first_source_frame"], e["frames"]) for e in s.attrs["episodes"]] == [(0, 6), (8, 6), (14, 6)]
    c = outcome.report["counts"]
    assert c["frames_backwards"] == 2 and c["splits_pose_jump"] == 1 and c["splits_backwards"] == 1
    assert c["frames_in"] == c["frames_out"] + c["frames_skipped"] == 20
    reasons = [x["reason"] for x in outcome.report["skipped"]]
    assert any("backwards" in r for r in reasons)
    # the same with a higher minimum: the 6-frame episodes are dropped, and listed
    outcome, s = ingest("gnm", data, tmp_path / "g7.zarr", small_camera(64, 48), rate=4.0, min_episode_frames=7)
    assert s.n_frames == 0
    c = outcome.report["counts"]
    assert c["episodes_short"] == 3 and c["frames_short"] == 18 and c["frames_skipped"] == 20
    assert sum(x["frames"] for x in outcome.report["skipped"]) == 20


def test_gnm_true_depth_follows_the_resize_with_nearest_sampling(tmp_path):
    data = tmp_path / "gnm"
    write_gnm_traj(data, "t0", frames=3)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 20, (3, 48, 64)).astype(np.float16)
    depth[:, :5, :5] = np.nan
    write_truth(data, "gs", [("ep000", "t0", depth)], small_camera(64, 48))
    outcome, s = ingest("gnm", data, tmp_path / "out" / "g.zarr", small_camera(64, 48), rate=4.0)
    assert s.has_depth_true and s.attrs["truth"] == "../gnm/_truth"
    assert s.attrs["episodes"][0]["truth_id"] == "ep000"
    u = np.floor((np.arange(416) + 0.5) * 64 / 416).astype(int)
    v = np.floor((np.arange(128) + 0.5) * 48 / 128).astype(int)
    for i in range(3):
        np.testing.assert_array_equal(s.depth_true(i), depth[i][v[:, None], u[None, :]].astype(np.float32))


# ----------------------------------------------------------------------------
# GO Stanford


def test_gs_raw_dual_fisheye_front_and_rear_lens(tmp_path):
    data = tmp_path / "gs"
    write_gnm_traj(data, "traj0", frames=3, image=theta_raw_frame, rate=3.0)
    outcome, s = ingest("gs", data, tmp_path / "front.zarr", validate_camera(THETA), rate=3.0,
                        options={"lens": "front"})
    assert s.attrs["image_kind"] == "raw_dual" and s.attrs["lens"] == "front"
    img = s.rgb(0).astype(int)
    assert img[64, 208, 0] > 150 and img[64, 208, 2] < 80  # the front (red) lens
    # the white mark at the top of the front circle is on the right once the crop is turned clockwise
    # (raw x 290..330, y 60..120 -> crop u 260..300, v 19..79 -> turned u 480..540, v 260..300)
    assert img[60:68, 362:398].min() > 200
    assert img[60:68, 18:54].min() < 100
    cam = s.attrs["camera"]
    assert cam["model"] == "kannala_brandt"
    # lens (cx 310, cy 321) -> crop at (30, 41) -> a clockwise turn of the 560 square -> 416x128
    assert cam["fx"] == pytest.approx(185 * 416 / 560) and cam["fy"] == pytest.approx(185 * 128 / 560)
    assert cam["cx"] == pytest.approx((559 - 280 + 0.5) * 416 / 560 - 0.5)
    assert cam["cy"] == pytest.approx((280 + 0.5) * 128 / 560 - 0.5)
    outcome, s = ingest("gs", data, tmp_path / "rear.zarr", validate_camera(THETA), rate=3.0,
                        options={"lens": "rear"})
    img = s.rgb(0).astype(int)
    assert img[64, 208, 2] > 150 and img[64, 208, 0] < 80  # the rear (blue) lens


def test_gs_raw_truth_depth_and_camera_agree_with_the_pixels(tmp_path):
    """A working pixel's ray, through the stored camera and mount, hits the raw pixel whose depth it got."""
    import torch

    from exaug.pipeline.cameras import Camera

    data = tmp_path / "gs"
    write_gnm_traj(data, "traj0", frames=2, image=theta_raw_frame, rate=3.0)
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 30, (2, 720, 1280)).astype(np.float16)
    write_truth(data, "gs", [("ep000", "traj0", depth)], THETA)
    outcome, s = ingest("gs", data, tmp_path / "g.zarr", validate_camera(THETA), rate=3.0,
                        options={"lens": "front"})
    work = s.camera()
    raw_front = Camera.from_manifest(validate_camera(THETA)).lens("front")
    uv = torch.tensor([[60.0, 64.0], [208.0, 64.0], [350.0, 100.0], [208.0, 20.0]], dtype=torch.float64)
    rays, ok = work.unproject(uv)
    assert ok.all()
    pts = (work.mount[:3, :3] @ rays.T).T  # robot-frame directions
    uv_raw, ok_raw = raw_front.project((raw_front.optical_from_robot[:3, :3] @ pts.T).T)
    assert ok_raw.all()
    for (u, v), (ur, vr) in zip(uv.long().tolist(), uv_raw.tolist()):
        # the nearest-sampled raw pixel is within a pixel of where the camera says the ray lands
        d = s.depth_true(0)[v, u]
        window = depth[0, int(round(vr)) - 1:int(round(vr)) + 2, int(round(ur)) - 1:int(round(ur)) + 2]
        assert np.any(window.astype(np.float32) == d)


def test_gs_raw_frames_keep_both_lenses_side_by_side_by_default(tmp_path):
    """lens both (the default): the front crop on the left, the rear on the right, each exactly
    what lens: front / lens: rear store, under one dual-fisheye camera whose lenses are those
    stores' cameras."""
    import torch

    data = tmp_path / "gs"
    write_gnm_traj(data, "traj0", frames=2, image=theta_raw_frame, rate=3.0)
    depth = np.random.default_rng(1).uniform(0.5, 30, (2, 720, 1280)).astype(np.float16)
    write_truth(data, "gs", [("ep000", "traj0", depth)], THETA)
    stores = {}
    for lens in ("both", "front", "rear"):
        opts = None if lens == "both" else {"lens": lens}
        _outcome, stores[lens] = ingest("gs", data, tmp_path / f"{lens}.zarr", validate_camera(THETA), rate=3.0,
                                        options=opts)
    s = stores["both"]
    assert s.attrs["lens"] == "both" and s.attrs["working_size"] == [832, 128]
    assert s.data["rgb"].shape[1:] == (128, 832, 3) and s.data["depth_true"].shape[1:] == (128, 832)
    for i in range(2):
        np.testing.assert_array_equal(s.rgb(i)[:, :416], stores["front"].rgb(i))
        np.testing.assert_array_equal(s.rgb(i)[:, 416:], stores["rear"].rgb(i))
        np.testing.assert_array_equal(s.depth_true(i)[:, :416], stores["front"].depth_true(i))
        np.testing.assert_array_equal(s.depth_true(i)[:, 416:], stores["rear"].depth_true(i))
    cam = s.camera()
    assert cam.model == "dual_fisheye" and (cam.width, cam.height) == (832, 128)
    assert cam.side_by_side_split() == 416
    # each lens is the single-lens store's camera, the rear one 416 px to the right
    g = torch.stack(torch.meshgrid(torch.arange(0, 416, 7.0), torch.arange(0, 128, 5.0), indexing="xy"), -1)
    g = g.reshape(-1, 2).double()
    for lens, shift in (("front", 0.0), ("rear", 416.0)):
        one = stores[lens].camera()
        rays, ok = one.unproject(g)
        mine, ok2 = cam.unproject(g + torch.tensor([shift, 0.0], dtype=torch.float64))
        assert ok.any() and torch.equal(ok, ok2)
        robot = (one.mount[:3, :3] @ rays[ok].T).T
        err = ((cam.mount[:3, :3] @ mine[ok].T).T - robot).abs().max()
        assert err < 1e-6, (lens, float(err))  # the stores' mounts went through rpy and back
        uv, vis = cam.project_robot(robot * 3.0 + cam.mount[:3, 3])
        assert vis.all() and torch.allclose(uv, g[ok] + torch.tensor([shift, 0.0], dtype=torch.float64), atol=1e-6)


def test_gs_cropped_front_images_are_detected(tmp_path):
    data = tmp_path / "gs"
    write_gnm_traj(data, "traj0", frames=3, size=(160, 160), rate=3.0)
    outcome, s = ingest("gs", data, tmp_path / "g.zarr", validate_camera(THETA), rate=3.0)
    assert s.attrs["image_kind"] == "cropped"
    # the default lens: both holds the one lens cropped images have, and the report says so
    assert s.attrs["lens"] == "front" and s.attrs["camera"]["model"] == "kannala_brandt"
    assert any("front lens only" in n for n in outcome.report["notes"])
    cam = s.attrs["camera"]
    # the official front crop (560 px square) resized to 160 and then to the working size
    assert cam["fx"] == pytest.approx(185 * 416 / 560) and cam["fy"] == pytest.approx(185 * 128 / 560)
    assert_frames_match_levels(s)


# ----------------------------------------------------------------------------
# Command line


def test_cli_ingest_recon_and_manifest(tmp_path):
    from exaug.cli import main

    write_recon(tmp_path / "recon", frames=9)
    cam_file = tmp_path / "cam.yaml"
    cam_file.write_text(yaml.safe_dump(small_camera(80, 60)))
    robot_file = tmp_path / "robot.yaml"
    robot_file.write_text(yaml.safe_dump({"radius": 0.25, "v_max": 1.0, "w_max": 1.5}))
    r = CliRunner().invoke(main, ["ingest", "--format", "recon", "--src", str(tmp_path / "recon"), "--out",
                                  str(tmp_path / "r.zarr"), "--camera", str(cam_file), "--robot", str(robot_file),
                                  "--rate", "4", "--min-episode-frames", "3"])
    assert r.exit_code == 0, r.output
    assert EpisodeStore(tmp_path / "r.zarr").n_frames == 9
    ds = tmp_path / "recon.yaml"
    ds.write_text(yaml.safe_dump({"name": "recon", "format": "recon", "source": "recon", "rate": 4.0,
                                  "robot": "robot.yaml", "camera": "cam.yaml"}))
    r = CliRunner().invoke(main, ["ingest", "--manifest", str(ds), "--out", str(tmp_path / "m.zarr")])
    assert r.exit_code == 0, r.output
    s = EpisodeStore(tmp_path / "m.zarr")
    assert s.attrs["dataset"] == "recon" and s.n_frames == 9
    rep = json.loads((tmp_path / "m.zarr" / "_stage.json").read_text())
    assert rep["counts"]["frames_in"] == 9
    # RECON without a rate is refused with a message, not guessed
    r = CliRunner().invoke(main, ["ingest", "--format", "recon", "--src", str(tmp_path / "recon"), "--out",
                                  str(tmp_path / "x.zarr"), "--camera", str(cam_file), "--robot", str(robot_file)])
    assert r.exit_code == 1 and "rate" in r.output


def test_kitti_sequences_with_different_calibrations_keep_their_own_cameras(tmp_path):
    write_kitti(tmp_path / "kitti", seq="00", frames=4, size=(124, 38))
    fx5 = write_kitti(tmp_path / "kitti", seq="05", frames=4, size=(124, 38))
    calib = fx5["seq_dir"] / "calib.txt"
    calib.write_text(calib.read_text().replace("7.188560000000e+02", "7.070912000000e+02"))
    outcome, s = ingest("kitti", tmp_path / "kitti", tmp_path / "k.zarr", kitti_camera((124, 38)), robot=CAR)
    assert s.attrs["camera_per_episode"] is True
    with pytest.raises(StoreError):
        s.camera()  # one camera for all would be wrong for some episodes
    assert s.camera(0).fx == pytest.approx(KITTI_00_FX * 416 / 124)
    assert s.camera(1).fx == pytest.approx(707.0912 * 416 / 124)
