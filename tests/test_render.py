"""Back-projection, J_geo clouds, the render stage and its shard store.

Stores are built tiny (a few frames at 24x40) with StoreWriter directly, in the
schemas of the team brief, so these tests do not depend on ingest or depth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from exaug.pipeline.backproject import area_weights, flying_pixels, jgeo_cloud, robot_points
from exaug.pipeline.cameras import Camera
from exaug.pipeline.errors import StageError
from exaug.pipeline.manifests import validate_camera
from exaug.pipeline.runner import Input, run_stage
from exaug.pipeline.schemas import jgeo_reach
from exaug.pipeline.stores import DEPTH_SCHEMA, EPISODES_SCHEMA, CloudStore, ShardStore, StoreWriter
from exaug.stages.clouds import CLOUD_PARAMS, CloudStage
from exaug.stages.render import RenderStage, shard_coverage

H, W = 24, 40
SRC = validate_camera({"model": "pinhole", "width": W, "height": H, "fx": 20.0, "fy": 20.0, "cx": 19.5,
                       "cy": 11.5, "mount": {"xyz": [0.1, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]}, "name": "src"})


def _finish(path: Path) -> None:
    (path / "_stage.json").write_text(json.dumps({"fingerprint": "test"}))


def scene_depth(n: int) -> np.ndarray:
    """z-depth of a box-like scene for SRC: a wall 3 m ahead, a nearer block on the
    left half of the lower rows (1.5 m), per frame shifted a little."""
    d = np.full((n, H, W), 3.0, np.float32)
    for i in range(n):
        d[i, 10:, : 15 + i] = 1.5
    return d


def make_stores(tmp: Path, n: int = 6, metric: bool = True, episodes=(4, 2), camera: dict = SRC, depth=None):
    """Episode and depth stores of ``n`` random-colour frames seen by ``camera`` (default SRC, with
    :func:`scene_depth`; another camera needs its ``depth`` (n, h, w))."""
    H, W = camera["height"], camera["width"]
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    ends = np.cumsum(episodes).astype(np.int64)
    assert ends[-1] == n
    ep = tmp / "episodes.zarr"
    w = StoreWriter(ep, EPISODES_SCHEMA, attrs={
        "dataset": "toy", "format": "gnm", "rate": 4.0, "robot": {"name": "r", "radius": 0.3, "v_max": 0.5,
                                                                  "w_max": 1.0},
        "camera": camera, "working_size": [W, H], "pair_window": 12,
        "episodes": [{"source": f"e{i}", "split": "train", "truth_id": None, "first_source_frame": 0}
                     for i in range(len(episodes))], "truth": None})
    w.appender("data/rgb", (n, H, W, 3), np.uint8).append(rgb)
    w.write("data/time", np.arange(n) / 4.0)
    w.write("data/pose", np.c_[np.arange(n) * 0.1, np.zeros(n), np.zeros(n)])
    w.write("data/vel", np.tile([0.4, 0.0], (n, 1)))
    w.write("data/cmd", np.full((n, 2), np.nan))
    w.write("data/collision", np.zeros(n, bool))
    w.write("data/source_frame", np.arange(n, dtype=np.int64))
    w.write("meta/episode_ends", ends)
    w.close()
    _finish(ep)
    dp = tmp / "depth.zarr"
    w = StoreWriter(dp, DEPTH_SCHEMA, attrs={"estimator": "gt", "metric": metric, "scale_source": "test",
                                             "camera": camera, "episodes_fingerprint": "x"})
    w.appender("data/depth", (n, H, W), np.float16).append(scene_depth(n) if depth is None else depth)
    w.write("meta/episode_ends", ends)
    w.close()
    _finish(dp)
    return ep, dp, rgb


def stages(tmp, ep, dp, camera: dict, params=None, name="shard.zarr"):
    inputs = {"episodes": Input(ep), "depth": Input(dp)}
    params = params or {}
    cloud_params = {k: v for k, v in params.items() if k in CLOUD_PARAMS}
    cs = CloudStage(tmp / "clouds.zarr", inputs=dict(inputs), params=cloud_params)
    rs = RenderStage(tmp / name, inputs={**inputs, "clouds": Input(cs.out, producer=cs)},
                     params={k: v for k, v in params.items() if k in RenderStage.PARAMS},
                     config={"camera": camera, "camera_name": camera["name"]})
    return cs, rs


# ----------------------------------------------------------------------------
# back-projection and J_geo


def test_area_weights_match_a_hand_computation():
    # A grid of points spaced 0.1 m along the image width and 0.2 m along its height.
    pts = torch.zeros(4, 5, 3)
    pts[..., 1] = torch.arange(5).float() * 0.1
    pts[..., 2] = torch.arange(4).float().view(4, 1) * 0.2
    valid = torch.ones(4, 5, dtype=torch.bool)
    valid[2, 2] = False
    w = area_weights(pts, valid)
    # interior pixel with all neighbours: |Q[i-1]-Q[i+1]| = 0.2 (width) x 0.4 (height)
    assert w[1, 1].item() == pytest.approx(0.2 * 0.4)
    # border pixel (0, 0): one-sided differences, doubled: 2*0.1 x 2*0.2
    assert w[0, 0].item() == pytest.approx(0.2 * 0.4)
    # (1, 2) lost its lower neighbour (2, 2): height factor is twice the upper gap
    assert w[1, 2].item() == pytest.approx(0.2 * 2 * 0.2)
    assert w[2, 2].item() == 0.0  # invalid pixels weigh nothing
    # a neighbour on another surface 5 m away is capped (2 * max_step)
    pts2 = pts.clone()
    pts2[3, :, 0] = 5.0
    w2 = area_weights(pts2, torch.ones(4, 5, dtype=torch.bool), max_step=0.5)
    assert w2[2, 1].item() == pytest.approx(0.2 * 1.0)


def test_flying_pixels_flag_edge_strays_not_slopes():
    d = torch.full((1, 9), 2.0)
    d[0, 5:] = 6.0
    d[0, 4] = 4.0  # stranded between the two surfaces
    assert flying_pixels(d.expand(5, 9).clone())[2].nonzero().flatten().tolist() == [4]
    ramp = (torch.arange(9).float() * 0.3 + 1.0).expand(5, 9).clone()
    assert not flying_pixels(ramp).any()
    grazing = (0.3 / torch.linspace(0.3, 0.05, 9)).expand(5, 9).clone()  # ground seen ever flatter
    assert not flying_pixels(grazing).any()


def test_robot_points_and_jgeo_band_radius():
    cam = Camera.from_manifest(SRC)
    depth = torch.from_numpy(scene_depth(1))
    pts, valid = robot_points(depth, cam)
    assert valid.all()
    # the centre pixel looks straight ahead from the mount: (0.1 + 3, 0, 0.5) in the robot frame
    c = pts[0, 11, 19].tolist()
    assert c[0] == pytest.approx(3.1, abs=1e-5) and c[2] == pytest.approx(0.5 + 0.5 * 3 / 20, abs=1e-5)
    (p, w), = jgeo_cloud(pts, valid, radius=2.0, band=(0.2, 0.65))
    assert len(p) and (p[:, 2] >= 0.2).all() and (p[:, 2] <= 0.65).all()
    assert (np.hypot(p[:, 0], p[:, 1]) <= 2.0).all() and (w > 0).all()
    assert jgeo_reach(8, 0.5, 4.0, 1.0) == pytest.approx(2.0)


# ----------------------------------------------------------------------------
# the stages


def test_identity_render_reproduces_the_source(tmp_path):
    ep, dp, rgb = make_stores(tmp_path)
    for method, name in (("nearest", "n.zarr"), ("paper", "p.zarr")):
        cs, rs = stages(tmp_path, ep, dp, SRC, params={"method": method}, name=name)
        run_stage(cs, progress=False)
        run_stage(rs, progress=False)
        sh = ShardStore(rs.out)
        img = np.asarray(sh.data["image"][:])
        val = np.asarray(sh.data["valid"][:])
        assert val.all()
        # Projection round-off is far below the 1/256 px grid of the splat: exact for both.
        assert np.array_equal(img, rgb), method
        assert shard_coverage(rs.out) == {"coverage": 1.0, "lens_pixels": 1.0, "lens_coverage": 1.0}


def test_shard_round_trip(tmp_path):
    ep, dp, rgb = make_stores(tmp_path)
    cam = validate_camera({"model": "kannala_brandt", "width": 16, "height": 12, "fx": 8.0, "fy": 8.0, "cx": 7.5,
                           "cy": 5.5, "mount": {"xyz": [0.2, 0.0, 0.3]}, "name": "fish"})
    cs, rs = stages(tmp_path, ep, dp, cam)
    run_stage(cs, progress=False)
    out = run_stage(rs, progress=False)
    sh = ShardStore(rs.out)
    n = len(rgb)
    assert sh.n_frames == n and sh.episode_ends.tolist() == [4, 6]
    assert sh.image(3).shape == (12, 16, 3) and sh.data["valid"].shape == (n, 12, 16)
    assert np.asarray(sh.data["episode"][:]).tolist() == [0, 0, 0, 0, 1, 1]
    assert np.allclose(np.asarray(sh.data["pose"][:, 0]), np.arange(n) * 0.1)
    for key in ("time", "vel", "cmd", "collision", "source_frame"):
        assert sh.data[key].shape[0] == n
    clouds = CloudStore(cs.out)
    for i in range(n):
        p, w = sh.cloud(i)
        q, v = clouds.cloud(i)
        assert np.array_equal(p, q) and np.array_equal(w, v)
    assert sum(len(sh.cloud(i)[0]) for i in range(n)) > 0
    a = sh.attrs
    assert a["schema"] == "exaug.shard/1" and a["camera_name"] == "fish" and a["camera"]["model"] == "kannala_brandt"
    assert a["depth_estimator"] == "gt" and a["depth_metric"] is True and a["height_band"] == [0.2, 0.65]
    # the clouds reach the farthest waypoint the trainer asks for (N_p frames at v_max) + the largest r_s
    r = a["cloud_reach"]
    assert a["pair_window"] == r["pair_window"] == 12 and r["v_max"] >= 0.5 and r["max_robot_radius"] == 1.0
    assert a["cloud_radius"] == pytest.approx(12 * r["v_max"] / 4.0 + 1.0)
    assert out.report["counts"]["frames_out"] == n


#: Two 24x24 upright lenses side by side (GS lens: both, at a test's size), on a robot.
DUAL_SRC = validate_camera({"model": "dual_fisheye", "width": 48, "height": 24, "fx": 8.5, "fy": 8.5, "cx": 11.5,
                            "cy": 11.5, "cx_rear": 35.5, "cy_rear": 11.5, "lens_roll": 0.0, "lens_roll_rear": 0.0,
                            "max_theta": 1.658, "lens_radius": 14.0, "name": "dual_src",
                            "mount": {"xyz": [0.0, 0.0, 0.46], "rpy": [0.0, 0.0, 0.0]}})


def test_a_two_lens_source_fills_both_lenses_of_a_spherical_target_and_its_clouds_hold_both(tmp_path):
    """GS with both lenses into the Vizbot's spherical camera: the rear lens of the target is filled
    from the source's rear lens (it was empty with the front lens alone), and each frame's J_geo
    cloud holds points ahead of the robot and behind it."""
    n = 4
    depth = np.full((n, 24, 48), 1.5, np.float32)  # within the J_geo cloud radius (2.5 m here)
    target = validate_camera(dict(DUAL_SRC, name="sphere", mount={"xyz": [0.1, 0.0, 0.55], "rpy": [0.0, 0.0, 0.0]}))
    ep, dp, rgb = make_stores(tmp_path, n=n, episodes=(n,), camera=DUAL_SRC, depth=depth)
    cs, rs = stages(tmp_path, ep, dp, target, params={"height_band": [-10.0, 10.0]})
    run_stage(cs, progress=False)
    run_stage(rs, progress=False)
    sh = ShardStore(rs.out)
    valid = np.asarray(sh.data["valid"][:])
    lens = Camera.from_manifest(target).valid_mask().numpy()
    for half in (slice(0, 24), slice(24, 48)):  # both lenses of the target, each mostly filled
        assert valid[:, :, half].sum() > 0.6 * n * lens[:, half].sum()
    cov = shard_coverage(rs.out)
    assert cov["lens_pixels"] == pytest.approx(lens.mean()) and cov["lens_coverage"] > 0.6
    for i in range(n):
        p, _w = sh.cloud(i)
        assert (p[:, 0] > 0.5).sum() > 20 and (p[:, 0] < -0.5).sum() > 20


def test_render_refuses_non_metric_depth(tmp_path):
    ep, dp, _ = make_stores(tmp_path, metric=False)
    cs, rs = stages(tmp_path, ep, dp, SRC)
    with pytest.raises(StageError, match="depth_scale"):
        run_stage(cs, progress=False)
    cs, rs = stages(tmp_path, ep, dp, SRC, params={"depth_scale": 2.0})
    run_stage(cs, progress=False)
    run_stage(rs, progress=False)
    assert ShardStore(rs.out).attrs["depth_scale"] == 2.0


# Target cameras that pass validation (tests/test_manifest_errors.py holds the limits) yet see
# nothing of SRC (90 deg wide, looking ahead): a principal point beyond the image, a mount looking
# back or up, fx at either end of the allowed range.
BLIND = {
    "principal-point-off-the-image": {"cx": 60.0},
    "looking-back": {"mount": {"xyz": [0.1, 0.0, 0.5], "rpy": [0.0, 0.0, math.pi]}},
    "looking-up": {"mount": {"xyz": [0.1, 0.0, 0.5], "rpy": [0.0, -math.pi / 2, 0.0]}},
    "fx-1e-3": {"fx": 1e-3, "fy": 1e-3},
    "fx-1e6": {"fx": 1e6, "fy": 1e6},
}


@pytest.mark.parametrize("case", BLIND)
def test_a_target_camera_that_sees_nothing_of_the_source_is_refused_naming_it(tmp_path, case):
    ep, dp, _ = make_stores(tmp_path)
    cam = validate_camera(dict(SRC, name="blind", **BLIND[case]))
    cs, rs = stages(tmp_path, ep, dp, cam)
    run_stage(cs, progress=False)
    with pytest.raises(StageError) as ei:
        run_stage(rs, progress=False)
    msg = str(ei.value)
    assert "target camera 'blind' sees nothing of source camera 'src'" in msg, msg
    assert "0 of its 40x24 pixels synthesised on every one of the 6 frames" in msg and "\n" not in msg, msg
    assert not rs.out.exists()  # no all-black shard


def test_render_cli_refuses_a_blind_camera_and_warns_about_a_barely_overlapping_one(tmp_path):
    """Coverage 0 on every frame: one line, exit 1, nothing published.  Under 1 % (here one column
    of 200, 0.5 %): the shard is written, with a warning naming the camera and the coverage on
    stderr and in _stage.json."""
    import yaml
    from click.testing import CliRunner

    from exaug.commands import render_cmd

    ep, dp, _ = make_stores(tmp_path)
    runner = CliRunner()
    for name, over in (("blind", {"cx": 60.0}), ("sliver", {"width": 200, "cx": 219.0})):
        cam = tmp_path / f"{name}.yaml"
        cam.write_text(yaml.safe_dump({**{k: v for k, v in SRC.items() if v is not None}, "name": name, **over}))
        out = tmp_path / "shards" / f"{name}.zarr"
        r = runner.invoke(render_cmd, ["--episodes", str(ep), "--depth", str(dp), "--camera", str(cam),
                                       "--out", str(out)])
        if name == "blind":
            errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
            assert r.exit_code == 1 and len(errors) == 1 and "Traceback" not in r.stderr + r.stdout, r.stderr
            assert "'blind' sees nothing" in errors[0] and not out.exists()
        else:
            assert r.exit_code == 0, r.stderr
            warnings = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
            assert len(warnings) == 1 and "'sliver': 0.5 % of its 200x24 pixels" in warnings[0], r.stderr
            report = json.loads((out / "_stage.json").read_text())
            assert report["valid_fraction"] == pytest.approx(0.005) and report["warnings"] == [
                warnings[0].split("] ", 1)[1]]


def test_frames_with_no_synthesised_pixel_are_a_warning(tmp_path):
    """Two frames whose depth hit nothing (NaN), rendered without the sky: black images; the
    render says how many, naming the camera, and still writes the shard (the others are good)."""
    d = scene_depth(6)
    d[:2] = np.nan
    ep, dp, _ = make_stores(tmp_path, depth=d)
    cs, rs = stages(tmp_path, ep, dp, SRC, params={"sky": False})
    run_stage(cs, progress=False)
    report = run_stage(rs, progress=False).report
    assert report["empty_frames"] == 2
    assert report["warnings"] == ["target camera 'src': 2 of 6 frames have no synthesised pixel (black training images)"]


def test_new_camera_reuses_depth_and_clouds(tmp_path):
    ep, dp, _ = make_stores(tmp_path)
    before = {p: p.stat().st_mtime_ns for p in dp.rglob("*") if p.is_file()}
    cs, rs = stages(tmp_path, ep, dp, SRC, name="a.zarr")
    assert run_stage(cs, progress=False).status == "ran"
    run_stage(rs, progress=False)
    cam_b = dict(SRC, name="narrow", width=20, height=20, fx=30.0, fy=30.0, cx=9.5, cy=9.5)
    cs2, rs2 = stages(tmp_path, ep, dp, validate_camera(cam_b), name="b.zarr")
    assert run_stage(cs2, progress=False).status == "cached"  # clouds not recomputed
    assert run_stage(rs2, progress=False).status == "ran"
    after = {p: p.stat().st_mtime_ns for p in dp.rglob("*") if p.is_file()}
    assert before == after  # the depth store was only read
    assert ShardStore(rs2.out).image(0).shape == (20, 20, 3)
    assert math.isfinite(ShardStore(rs2.out).attrs["cloud_radius"])


def test_render_cli_and_inspect(tmp_path):
    import open3d as o3d
    import yaml
    from click.testing import CliRunner

    from exaug.commands import render_cmd
    from exaug.stages.inspect import inspect_cmd

    ep, dp, _ = make_stores(tmp_path)
    cam = tmp_path / "fish.yaml"
    cam.write_text(yaml.safe_dump({"model": "kannala_brandt", "width": 16, "height": 12, "fx": 8.0, "fy": 8.0,
                                   "cx": 7.5, "cy": 5.5, "mount": {"xyz": [0.2, 0.0, 0.3]}}))
    out = tmp_path / "shards" / "fish.zarr"
    r = CliRunner().invoke(render_cmd, ["--episodes", str(ep), "--depth", str(dp), "--camera", str(cam),
                                        "--out", str(out), "--method", "nearest"])
    assert r.exit_code == 0, r.output
    assert ShardStore(out).attrs["method"] == "nearest" and (tmp_path / "shards" / "_clouds").is_dir()
    png, ply = tmp_path / "sheet.png", tmp_path / "f.ply"
    r = CliRunner().invoke(inspect_cmd, [str(out), "--frame", "2", "--out", str(png), "--ply", str(ply)])
    assert r.exit_code == 0, r.output
    import cv2

    sheet = cv2.imread(str(png))
    assert sheet is not None and sheet.shape[1] > 3 * 192  # source, depth, synthetic, cloud tiles
    assert len(o3d.io.read_point_cloud(str(ply)).points) > 0
    r = CliRunner().invoke(inspect_cmd, [str(out), "--frame", "99"])
    assert r.exit_code == 1 and "out of range" in r.output


def test_render_cli_refuses_non_metric_depth_with_a_message(tmp_path):
    import yaml
    from click.testing import CliRunner

    from exaug.commands import render_cmd

    ep, dp, _ = make_stores(tmp_path, metric=False)
    cam = tmp_path / "src.yaml"
    cam.write_text(yaml.safe_dump({k: v for k, v in SRC.items() if v is not None}))
    r = CliRunner().invoke(render_cmd, ["--episodes", str(ep), "--depth", str(dp), "--camera", str(cam),
                                        "--out", str(tmp_path / "s.zarr")])
    assert r.exit_code == 1 and "not metric" in r.output and "depth_scale" in r.output


# ----------------------------------------------------------------------------
# the torch path (CUDA, no C compiler) against the render kernel, which defines the bytes
# (tests/test_render_bytes.py holds the kernel to golden sha256s)

#: A distorted fisheye source (RECON's ELP at a small working size, tilted down), 20 % off-axis.
FISH_SRC = {"model": "kannala_brandt", "width": 64, "height": 40, "fx": 22.0, "fy": 21.0, "cx": 31.7, "cy": 19.6,
            "k1": 0.03, "k2": -0.01, "k3": 0.002, "k4": -0.0003, "max_theta": 1.6, "name": "fish_src",
            "mount": {"xyz": [0.05, 0.01, 0.45], "rpy": [0.0, 0.12, 0.03]}}

#: Target cameras: every camera model, the shapes the paper uses and harder ones.
SYNTH_TARGETS = {
    "pinhole": {"model": "pinhole", "width": 32, "height": 24, "fx": 23.0, "fy": 30.0, "cx": 15.8, "cy": 11.4,
                "mount": {"xyz": [0.2, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}},
    "pinhole_distorted": {"model": "pinhole", "width": 30, "height": 26, "fx": 19.0, "fy": 20.5, "cx": 14.2,
                          "cy": 12.9, "k1": -0.21, "k2": 0.05, "p1": 0.002, "p2": -0.001, "k3": 0.01,
                          "mount": {"xyz": [0.25, 0.05, 0.35], "rpy": [0.05, 0.1, -0.2]}},
    "kannala_brandt": {"model": "kannala_brandt", "width": 32, "height": 32, "fx": 13.5, "fy": 18.0, "cx": 15.9,
                       "cy": 15.9, "mount": {"xyz": [0.2, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}},
    "kannala_brandt_lens": {"model": "kannala_brandt", "width": 36, "height": 30, "fx": 12.0, "fy": 12.5,
                            "cx": 17.6, "cy": 14.3, "k1": 0.02, "k2": -0.01, "k3": 0.003, "k4": -0.0005,
                            "max_theta": 1.9, "lens_radius": 16.0,
                            "mount": {"xyz": [0.1, -0.1, 0.5], "rpy": [0.0, 0.3, 0.4]}},
    "dual_fisheye": {"model": "dual_fisheye", "width": 64, "height": 32, "fx": 10.0, "fy": 10.0, "cx": 15.5,
                     "cy": 15.5, "cx_rear": 47.5, "cy_rear": 15.5, "k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0,
                     "lens_roll": 0.0, "lens_roll_rear": 0.0, "max_theta": 1.658, "lens_radius": 16.6,
                     "mount": {"xyz": [0.2, 0.0, 0.6], "rpy": [0.0, 0.15, 0.0]}},
    "ucm": {"model": "ucm", "width": 32, "height": 28, "fx": 14.0, "fy": 14.5, "cx": 15.6, "cy": 13.7, "alpha": 0.6,
            "mount": {"xyz": [0.2, 0.0, 0.4], "rpy": [0.0, 0.1, 0.0]}},
    "eucm": {"model": "eucm", "width": 32, "height": 28, "fx": 13.0, "fy": 13.5, "cx": 15.6, "cy": 13.7,
             "alpha": 0.62, "beta": 1.1, "mount": {"xyz": [0.2, 0.0, 0.4], "rpy": [0.0, 0.1, 0.0]}},
    "double_sphere": {"model": "double_sphere", "width": 34, "height": 30, "fx": 11.0, "fy": 11.0, "cx": 16.6,
                      "cy": 14.6, "xi": -0.2, "alpha": 0.59, "mount": {"xyz": [0.25, 0.0, 0.45], "rpy": [0.0, 0.17, 0.0]}},
    "equirectangular": {"model": "equirectangular", "width": 48, "height": 24, "fx": 48 / (2 * math.pi),
                        "fy": 24 / math.pi, "cx": 23.5, "cy": 11.5, "mount": {"xyz": [0.2, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}},
    "learned": {"model": "learned", "width": 36, "height": 28, "slopes": [0.2, 0.1, 0.3, 0.05],
                "widths": [0.3, 0.3, 0.2, 0.2], "sx": 0.95, "sy": 0.9, "ox": 0.02, "oy": -0.01,
                "mount": {"xyz": [0.2, 0.0, 0.4], "rpy": [0.0, 0.05, 0.0]}},
}


def _synth_inputs(src: Camera, B: int = 3, seed: int = 0):
    """Depth with what the synthesis treats specially: sky (NaN), zero and negative depth,
    flying pixels at occlusion edges; random colours."""
    g = torch.Generator().manual_seed(seed)
    H, W = src.height, src.width
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    d = 1.5 + 2.5 * (uu > W * 0.6).float() + 0.3 * torch.sin(uu / 5) + 0.05 * torch.rand(B, H, W, generator=g)
    d[:, : H // 5] = float("nan")  # sky
    d[:, H // 2, W // 3] = 0.0
    d[:, H // 2 + 1, W // 3] = -1.0
    d[:, :, int(W * 0.6)] = 2.7  # a column stranded between the two surfaces
    d[1:, 5:9, 3:7] = float("inf")
    rgb = torch.randint(0, 256, (B, H, W, 3), generator=g, dtype=torch.uint8)
    return d, rgb


def _agreeing(a, av, b, bv) -> float:
    """The share of pixels valid in either image that are valid in both with the same colour."""
    either = av | bv
    same = av & bv & (a == b).all(-1)
    return float(same.sum() / max(1, either.sum()))


@pytest.mark.usefixtures("render_kernel")
@pytest.mark.parametrize("name", list(SYNTH_TARGETS))
def test_torch_synthesis_agrees_with_the_kernel_for_every_target_model(name):
    from exaug.pipeline.backproject import SKY_DEPTH
    from exaug.pipeline.viewsynth import synthesize

    src = Camera.from_manifest(FISH_SRC)
    cam = Camera.from_manifest(SYNTH_TARGETS[name])
    depth, rgb = _synth_inputs(src)
    for method, sky in (("paper", SKY_DEPTH), ("nearest", None)):
        kw = dict(sky_depth=sky, rel_jump=0.04, ratio=2.5)
        a, av = synthesize(depth, rgb, src, cam, method, backend="torch", **kw)
        b, bv = synthesize(depth, rgb, src, cam, method, backend="kernel", **kw)
        assert bv.mean() > 0.2, (name, method)  # a real render, not an empty one
        assert _agreeing(a, av, b, bv) >= 0.999, (name, method)


@pytest.mark.usefixtures("render_kernel")
@pytest.mark.parametrize("name", list(SYNTH_TARGETS))
def test_torch_back_projection_and_projection_agree_with_the_kernel_within_tolerance(name):
    from exaug.pipeline import splat_kernel
    from exaug.pipeline.backproject import SKY_DEPTH, _torch_rays, colored_cloud, robot_rays
    from exaug.pipeline.viewsynth import lens_keys, target_lenses

    src = Camera.from_manifest(FISH_SRC)
    kd, ko, kok, _ = splat_kernel.rays_cpu(src)
    td, to, tok, _ = _torch_rays(src)
    assert np.array_equal(tok.numpy(), kok) and np.abs(td.numpy() - kd)[kok].max() < 1e-6
    depth, rgb = _synth_inputs(src, seed=1)
    pts, col, ok = colored_cloud(depth, rgb, src, sky_depth=SKY_DEPTH)
    dirs, origin, ray_ok = robot_rays(src)
    p2, c2, o2 = splat_kernel.cloud_cpu(depth, rgb, dirs, origin, ray_ok, sky_depth=SKY_DEPTH)
    B = depth.shape[0]
    pts, col, ok = pts.reshape(B, -1, 3), col.reshape(B, -1, 3), ok.reshape(B, -1)
    # the points are products and sums of the same rays: the same bits on both paths
    assert torch.equal(ok, o2) and torch.equal(col, c2)
    assert torch.equal(pts[ok], p2[ok]) and torch.isnan(p2[~ok]).all()
    n_seen = 0
    for lens, _ in target_lenses(Camera.from_manifest(SYNTH_TARGETS[name])):
        uv, key = lens_keys(pts, ok, lens)
        uv2, key2 = splat_kernel.lens_keys_cpu(pts, ok, lens)
        seen, seen2 = torch.isfinite(key), torch.isfinite(key2)
        both = seen & seen2
        n_seen += int(seen2.sum())
        assert int((seen != seen2).sum()) <= 1e-3 * max(1, int(seen2.sum())), name  # only at the image's edge
        if both.any():
            assert float((uv - uv2)[both].abs().max()) <= splat_kernel.TORCH_UV_TOLERANCE_PX, name
            assert float(((key - key2) / key2)[both].abs().max()) < 1e-6, name
    assert n_seen > 1000


@pytest.mark.usefixtures("render_kernel")
@pytest.mark.parametrize("name", list(SYNTH_TARGETS))
def test_every_camera_model_as_a_source_has_the_same_rays_on_torch_and_the_kernel(name):
    from exaug.pipeline import splat_kernel
    from exaug.pipeline.backproject import _torch_rays

    src = Camera.from_manifest(SYNTH_TARGETS[name])
    kd, ko, kok, klens = splat_kernel.rays_cpu(src)
    td, to, tok, tsky = _torch_rays(src)
    assert kok.mean() > 0.3, name
    # a ray's validity may differ only where it is at the edge of the incidence limit
    assert (tok.numpy() != kok).sum() <= 2 and (tsky.numpy() != (kok & klens)).sum() <= 2, name
    both = tok.numpy() & kok
    assert np.abs(td.numpy() - kd)[both].max() < 1e-5 * max(1.0, float(np.abs(kd[both]).max())), name
    assert np.array_equal(to.numpy(), ko), name


@pytest.mark.usefixtures("render_kernel")
def test_a_dual_fisheye_source_back_projects_both_lenses_each_along_its_own_axis():
    """GS with both lenses: every pixel within MAX_INCIDENCE_DEG of its own lens's axis gives a
    point, z-depth along that axis (the rear lens's: -z of the camera), and the point lands back
    on its pixel; no pixel of one lens gives a point the other lens owns."""
    from exaug.pipeline.backproject import COS_MAX_INCIDENCE, jgeo_cloud, robot_points

    cam = Camera.from_manifest(SYNTH_TARGETS["dual_fisheye"])
    depth = torch.full((1, cam.height, cam.width), 2.0)
    pts, valid = robot_points(depth, cam, remove_flying=False)
    front = torch.from_numpy(cam.front_pixels())
    rays, lens_ok = cam.ray_grid()
    along = rays[..., 2] * cam.lens_sign()
    assert torch.equal(valid[0], lens_ok & (along > COS_MAX_INCIDENCE))
    assert valid[0][front].sum() > 100 and valid[0][~front].sum() == valid[0][front].sum()  # mirror images
    opt = (cam.optical_from_robot[:3, :3].float() @ pts[0][valid[0]].T).T + cam.optical_from_robot[:3, 3].float()
    z_expected = torch.where(front[valid[0]], 2.0, -2.0)
    assert torch.allclose(opt[:, 2], z_expected, atol=1e-5)
    uv, ok = cam.project_robot(pts[0][valid[0]].double())
    assert ok.all() and (uv - cam.pixel_grid()[valid[0]]).abs().max() < 1e-3
    # the J_geo cloud holds both lenses' points: ahead of the robot and behind it
    (p, w), = jgeo_cloud(pts, valid, 10.0, band=(-10.0, 10.0))
    x_robot = p[:, 0] - float(cam.mount[0, 3])
    assert (x_robot > 0.5).sum() > 50 and (x_robot < -0.5).sum() > 50 and (w > 0).all()


@pytest.mark.usefixtures("render_kernel")
def test_the_incidence_limit_is_a_setting_that_keeps_old_fingerprints_unset_and_agrees_on_both_paths(tmp_path):
    """params.render.max_incidence_deg: unset, the stages' params (so their fingerprints) are the
    ones they had before it existed and the limit is 80 deg; set, more of a wide lens's rim gives
    points, the same ones on torch and the kernel."""
    from exaug.pipeline import splat_kernel
    from exaug.pipeline.backproject import MAX_INCIDENCE_DEG, _torch_rays, incidence_cos
    from exaug.pipeline.manifests import ManifestError

    ep, dp, _ = make_stores(tmp_path)
    cs, rs = stages(tmp_path, ep, dp, SRC)
    assert "max_incidence_deg" not in cs.params and "max_incidence_deg" not in rs.params
    cs85, rs85 = stages(tmp_path, ep, dp, SRC, params={"max_incidence_deg": 85.0})
    assert cs85.params["max_incidence_deg"] == rs85.params["max_incidence_deg"] == 85.0
    assert cs85.fingerprint() != cs.fingerprint() and rs85.fingerprint() != rs.fingerprint()
    with pytest.raises(ManifestError, match="max_incidence_deg"):
        stages(tmp_path, ep, dp, SRC, params={"max_incidence_deg": 90.0})
    assert incidence_cos(None) == incidence_cos(MAX_INCIDENCE_DEG)  # the kernel's literal is cos(80 deg)
    cam = Camera.from_manifest(SYNTH_TARGETS["dual_fisheye"])  # 95 deg lenses
    n80 = splat_kernel.rays_cpu(cam)[2].sum()
    k = splat_kernel.rays_cpu(cam, max_incidence_deg=88.0)
    t = _torch_rays(cam, max_incidence_deg=88.0)
    assert k[2].sum() > n80 and (t[2].numpy() != k[2]).sum() <= 2
    both = t[2].numpy() & k[2]
    assert np.abs(t[0].numpy() - k[0])[both].max() < 1e-4 * np.abs(k[0][both]).max()


def test_synthesis_refuses_a_forced_kernel_for_inputs_it_does_not_take():
    from exaug.pipeline.viewsynth import synthesize

    src = Camera.from_manifest(FISH_SRC)
    cam = Camera.from_manifest(SYNTH_TARGETS["pinhole"])
    depth, rgb = _synth_inputs(src)
    with pytest.raises(ValueError, match="uint8"):
        synthesize(depth, rgb.float(), src, cam, backend="kernel")
    a, av = synthesize(depth, rgb.float(), src, cam)  # auto: torch takes it
    assert av.any()


@pytest.mark.usefixtures("render_kernel")
def test_the_render_stage_on_torch_agrees_with_the_kernel_and_the_shard_says_which_ran(tmp_path, monkeypatch):
    from exaug.pipeline import splat_kernel

    ep, dp, _ = make_stores(tmp_path)
    fish = validate_camera(dict(SYNTH_TARGETS["kannala_brandt_lens"], name="fish"))
    outs = []
    for use_kernel in (True, False):
        if not use_kernel:  # as on a machine without a C compiler
            monkeypatch.setattr(splat_kernel, "available", lambda: False)
        cs, rs = stages(tmp_path, ep, dp, fish, name=f"k{int(use_kernel)}.zarr")
        run_stage(cs, progress=False)
        run_stage(rs, progress=False)
        sh = ShardStore(rs.out)
        outs.append((np.asarray(sh.data["image"][:]), np.asarray(sh.data["valid"][:]),
                     sh.attrs["provenance"]["render_backend"]))
    (a, av, ka), (b, bv, kb) = outs
    assert ka == ["kernel"], ka
    assert kb == ["torch"], kb
    assert av.mean() > 0.2 and _agreeing(a, av, b, bv) >= 0.999


def test_read_frames_gives_zarrs_values_across_shards_and_names_a_damaged_chunk(tmp_path):
    from exaug.pipeline.errors import StoreError
    from exaug.pipeline.stores import DepthStore

    n = 11
    rng = np.random.default_rng(0)
    # smooth depth, so that blosc compresses the frames (it stores incompressible ones as they are)
    d = (np.linspace(1.0, 4.0, 16 * 24).reshape(1, 16, 24) + rng.random((n, 1, 1))).astype(np.float16)
    d[2, 1, 1] = np.nan
    d[4:8] = np.nan  # a shard of fill values only: zarr writes no file for it
    w = StoreWriter(tmp_path / "d.zarr", DEPTH_SCHEMA, attrs={"estimator": "gt", "metric": True})
    w.appender("data/depth", d.shape, np.float16, shard_frames=4).append(d)
    w.write("meta/episode_ends", np.array([n]))
    w.close()
    _finish(tmp_path / "d.zarr")
    ds = DepthStore(tmp_path / "d.zarr")
    for a, b in ((0, n), (3, 9), (4, 8), (5, 5), (10, 11)):
        got, want = ds.read_frames("depth", a, b), np.asarray(ds.data["depth"][a:b])
        assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True), (a, b)
    shard = tmp_path / "d.zarr" / "data" / "depth" / "c" / "2" / "0" / "0"
    raw = bytearray(shard.read_bytes())
    index = np.frombuffer(bytes(raw[-4 - 16 * 4:-4]), "<u8").reshape(4, 2)
    off, nb = int(index[1, 0]), int(index[1, 1])
    for i in range(off + 16, off + nb):  # the second frame's blosc payload, its header kept
        raw[i] ^= 0xA5
    shard.write_bytes(bytes(raw))
    for read in (lambda st: st.read_frames("depth", 8, 11), lambda st: np.asarray(st.data["depth"][8:11])):
        with pytest.raises(StoreError, match=r"damaged store: array data/depth: chunk file data/depth/c/2/0/0 cannot "
                                             r"be decoded"):  # as zarr's own reads say it
            read(DepthStore(tmp_path / "d.zarr"))


def test_bench_reports_the_stage_against_its_kernel_for_every_paper_camera():
    # make bench's render figures: per paper camera the stage's partition work, the kernel alone and
    # their ratio, each a positive finite number (a tiny partition: the figures' shape, not their size)
    from exaug.pipeline.manifests import PAPER_TARGET_CAMERAS
    from exaug.pipeline.viewsynth import bench

    out = bench(batch=2, repeats=1, episodes=(3, 2))
    for name in PAPER_TARGET_CAMERAS:
        stem = Path(name).stem
        for fig in ("fps", "synth_fps", "torch_fps", "kernel_fps", "vs_kernel"):
            v = out[f"render_{stem}_{fig}"]
            assert math.isfinite(v) and v > 0, (stem, fig, v)
        assert out[f"render_{stem}_vs_kernel"] == pytest.approx(
            out[f"render_{stem}_fps"] / out[f"render_{stem}_kernel_fps"], rel=1e-9)
