"""Depth: official-weights layout, camera maths, losses, metrics, the depth stage, training."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from exaug.depthnet.camera import (
    LearnedCamera,
    learned_camera_manifest,
    manifest_drops,
    odometry_camera_motion,
)
from exaug.depthnet.decoder import DepthDecoderLearnedCamera, disp_to_depth
from exaug.depthnet.losses import SSIM, min_reprojection_loss
from exaug.depthnet.metrics import DepthEvaluator, compute_errors, depth_quality, run_pairs
from exaug.depthnet.official import DEPTH_FILE, ENCODER_FILE, WeightsError, load_official
from exaug.depthnet.resnet import ResnetEncoder
from exaug.pipeline.checkpoints import save_torch
from exaug.pipeline.errors import StageError
from exaug.pipeline.manifests import validate_camera
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EPISODES_SCHEMA, DepthStore, StoreWriter

torch.set_num_threads(1)

W, H = 96, 64  # the smallest sizes whose /32 feature maps can be reflection-padded



def save_official_layout(encoder: ResnetEncoder, decoder: DepthDecoderLearnedCamera, folder: str | Path,
                         height: int = 128, width: int = 416) -> None:
    """Write a pair of files in the released layout (the authors' depth network's two files)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    enc_state = dict(encoder.state_dict(), height=height, width=width, use_stereo=False)
    save_torch(enc_state, folder / ENCODER_FILE)
    save_torch(decoder.state_dict(), folder / DEPTH_FILE)


def make_episode_store(path: Path, n_eps=2, frames=8, w=W, h=H, truth=True, camera=None, fmt="recon",
                       splits=("train", "test"), episode_cameras=None) -> Path:
    """A tiny finished episode store: a textured wall moving closer, poses driving forward."""
    rng = np.random.default_rng(0)
    n = n_eps * frames
    tex = rng.integers(0, 255, (h, 4 * w, 3), dtype=np.uint8)
    rgb = np.stack([np.roll(tex, -3 * (i % frames), axis=1)[:, :w] for i in range(n)])
    pose = np.zeros((n, 3))
    pose[:, 0] = np.tile(np.arange(frames) * 0.2, n_eps)
    cam = camera or {"model": "pinhole", "width": w, "height": h, "fx": w / 2, "fy": w / 2,
                     "cx": (w - 1) / 2, "cy": (h - 1) / 2, "mount": {"xyz": [0.2, 0, 0.5], "rpy": [0, 0, 0]}}
    wr = StoreWriter(path, EPISODES_SCHEMA, attrs={
        "dataset": "tiny", "format": fmt, "rate": 3.0, "robot": {"radius": 0.2}, "camera": validate_camera(cam),
        "working_size": [w, h], "truth": None, "provenance": {},
        "camera_per_episode": episode_cameras is not None,
        "episodes": [{"source": f"ep{e}", "split": splits[e % len(splits)], "truth_id": f"ep{e:03d}",
                      "first_source_frame": 0,
                      **({"camera": validate_camera(episode_cameras[e])} if episode_cameras else {})}
                     for e in range(n_eps)]})
    wr.appender("data/rgb", (n, h, w, 3), np.uint8).append(rgb)
    wr.write("data/time", np.arange(n) / 3.0)
    wr.write("data/pose", pose)
    wr.write("data/vel", np.zeros((n, 2)))
    wr.write("data/cmd", np.full((n, 2), np.nan))
    wr.write("data/collision", np.zeros(n, bool))
    wr.write("data/source_frame", np.tile(np.arange(frames), n_eps).astype(np.int64))
    if truth:
        d = np.broadcast_to(np.linspace(2, 10, w, dtype=np.float32), (n, h, w)).astype(np.float16)
        wr.appender("data/depth_true", (n, h, w), np.float16).append(d)
    wr.write("meta/episode_ends", np.arange(1, n_eps + 1, dtype=np.int64) * frames)
    wr.close()
    (path / "_stage.json").write_text(json.dumps({"fingerprint": "test-episodes"}))
    return path


# ----------------------------------------------------------------------------
# Official weights


def test_official_weights_load_with_strict_keys(tmp_path):
    enc = ResnetEncoder(18)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16)
    save_official_layout(enc, dec, tmp_path)
    state = torch.load(tmp_path / "encoder.pth", weights_only=True)
    assert {"height", "width", "use_stereo"} <= set(state)
    assert "encoder.fc.weight" in state and "encoder.layer2.0.downsample.1.running_var" in state
    dstate = torch.load(tmp_path / "depth.pth", weights_only=True)
    assert "decoder.0.conv.conv.weight" in dstate and "decoder.10.conv.weight" in dstate
    assert tuple(dstate["decoder.24.weight"].shape) == (36, 256)
    assert tuple(dstate["decoder.23.weight"].shape) == (256, 1024)
    e2, d2, meta = load_official(tmp_path)
    assert meta["width"] == 416 and meta["height"] == 128 and meta["num_bins"] == 16
    for k, v in dec.state_dict().items():
        assert torch.equal(d2.state_dict()[k], v), k
    # At the official size the camera head sees 512 x 1 x 2 features (no pooling).
    with torch.no_grad():
        outs, drops, widths, rng, off = d2(e2(torch.rand(1, 3, 128, 416)))
    assert outs[("disp", 0)].shape == (1, 1, 128, 416) and drops.shape == (1, 16)
    assert torch.allclose(widths.sum(1), torch.ones(1), atol=1e-4) or widths.sum() == 0


def test_official_weights_mismatch_names_the_keys(tmp_path):
    enc = ResnetEncoder(18)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16)
    save_official_layout(enc, dec, tmp_path)
    d = torch.load(tmp_path / "depth.pth", weights_only=True)
    d["decoder.99.weight"] = d.pop("decoder.20.weight")
    torch.save(d, tmp_path / "depth.pth")
    with pytest.raises(WeightsError) as ei:
        load_official(tmp_path)
    msg = str(ei.value)
    assert "decoder.20.weight" in msg and "decoder.99.weight" in msg and "missing" in msg and "unexpected" in msg
    e = torch.load(tmp_path / "encoder.pth", weights_only=True)
    del e["use_stereo"]
    torch.save(e, tmp_path / "encoder.pth")
    with pytest.raises(WeightsError, match="use_stereo"):
        load_official(tmp_path)
    with pytest.raises(WeightsError, match="not found"):
        load_official(encoder=tmp_path / "nope.pth", depth=tmp_path / "depth.pth")


# ----------------------------------------------------------------------------
# Camera maths


def test_learned_camera_projection_inverts_backprojection():
    g = torch.Generator().manual_seed(1)
    b, k = 3, 16
    slopes = torch.rand(b, k, generator=g)
    widths = torch.rand(b, k, generator=g) + 0.1
    widths = widths / widths.sum(1, keepdim=True)
    c = torch.cumsum(slopes, 1)
    drops = c * widths / (c * widths).sum(1, keepdim=True)
    rng = 0.3 + 0.4 * torch.rand(b, 2, generator=g)
    off = 0.1 * (torch.rand(b, 2, generator=g) - 0.5)
    cam = LearnedCamera(drops.double(), widths.double(), rng.double(), off.double(), H, W)
    depth = 1 + 5 * torch.rand(b, 1, H, W, generator=g).double()
    pts = cam.backproject(depth)
    assert torch.allclose(pts[:, 2], depth.reshape(b, -1))  # z-depth
    uv, valid = cam.project(pts)
    v, u = torch.meshgrid(torch.arange(H).double(), torch.arange(W).double(), indexing="ij")
    ref = torch.stack([u.reshape(-1), v.reshape(-1)], 1).expand(b, -1, -1)
    assert valid.float().mean() > 0.95
    assert (uv - ref)[valid].abs().max() < 1e-3


def test_learned_camera_manifest_round_trips_and_validates():
    k = 16
    slopes = np.random.default_rng(2).random(k)
    widths = np.full(k, 1 / k)
    c = np.cumsum(slopes)
    drops = c * widths / (c * widths).sum()
    m = learned_camera_manifest(drops, widths, [0.6, 0.4], [0.01, -0.02], 416, 128,
                                mount={"xyz": [0.2, 0, 0.3], "rpy": [0, 0, 0]})
    validate_camera(m)  # a valid manifest for back-projection downstream
    d2, w2 = manifest_drops(m)
    assert np.allclose(d2, drops, atol=1e-9) and np.allclose(w2, widths)


def test_odometry_motion_driving_forward_moves_points_away_in_the_earlier_frame():
    mount = {"xyz": [0.2, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]}
    T = odometry_camera_motion(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0]), mount)
    p = T @ np.array([0.0, 0.0, 5.0, 1.0])  # 5 m ahead of the later (target) camera
    assert np.allclose(p[:3], [0.0, 0.0, 6.0])
    # A left turn of the robot: a point straight ahead of the target camera lies to the left
    # (negative optical x) in the source camera... after turning left it was to the right? check sign:
    T = odometry_camera_motion(np.array([0.0, 0.0, math.pi / 2]), np.zeros(3), {"xyz": [0, 0, 0], "rpy": [0, 0, 0]})
    p = T @ np.array([0.0, 0.0, 1.0, 1.0])  # ahead of the target = robot +y of the source = left = -x optical
    assert np.allclose(p[:3], [-1.0, 0.0, 0.0], atol=1e-12)


# ----------------------------------------------------------------------------
# Losses and metrics


def test_ssim_and_min_reprojection_with_automask():
    g = torch.Generator().manual_seed(0)
    tgt = torch.rand(2, 3, 16, 24, generator=g)
    assert SSIM()(tgt, tgt).max() < 1e-6
    good, bad = tgt.clone(), torch.rand(2, 3, 16, 24, generator=g)
    loss_good, _ = min_reprojection_loss([good, bad], [bad, bad], tgt)
    loss_bad, _ = min_reprojection_loss([bad, bad], [torch.rand_like(bad), torch.rand_like(bad)], tgt)
    assert loss_good < 1e-4 < loss_bad
    # A static scene (sources identical to the target) is masked out by the auto-mask.
    _, mask = min_reprojection_loss([bad], [tgt], tgt)
    assert mask.mean() < 0.01


def test_metrics_perfect_and_median_scaling():
    gt = np.linspace(1, 20, 1000)
    e = compute_errors(gt, gt)
    assert e["abs_rel"] == 0 and e["rmse"] == 0 and e["a1"] == 1
    ev = DepthEvaluator(0.1, 80)
    ev.add(gt.reshape(20, 50), 0.5 * gt.reshape(20, 50))  # right shape, half the scale
    r = ev.result()
    assert r["median"]["abs_rel"] < 1e-9 and abs(r["metric"]["abs_rel"] - 0.5) < 1e-9
    assert abs(r["scale_ratio"] - 2.0) < 1e-9


# ----------------------------------------------------------------------------
# The depth stage


def test_gt_depth_store_copies_truth(tmp_path):
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "ep.zarr")
    out = tmp_path / "depth" / "gt.zarr"
    oc = run_stage(depth_stage(eps, out, "gt"), progress=False)
    ds = DepthStore(out)
    assert ds.attrs["schema"] == "exaug.depth/1" and ds.attrs["metric"] is True
    assert ds.attrs["estimator"] == "gt" and "ground truth" in ds.attrs["scale_source"]
    assert ds.attrs["camera"]["model"] == "pinhole" and ds.attrs["episodes_fingerprint"] == "test-episodes"
    assert ds.data["depth"].dtype == np.float16 and ds.data["depth"].shape == (16, H, W)
    assert np.array_equal(np.asarray(ds.data["depth"][:]), np.asarray(__import__("zarr").open_group(
        str(eps), mode="r")["data/depth_true"][:]))
    assert list(ds.episode_ends) == [8, 16] and oc.report["counts"]["frames_out"] == 16
    q = depth_quality({"tiny/gt": (out, eps)})
    assert q["results"]["tiny/gt"]["metric"]["abs_rel"] == 0 and "| tiny/gt | metric | 8 |" in q["markdown"]


def test_gt_without_truth_is_a_clear_error(tmp_path):
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "ep.zarr", truth=False)
    with pytest.raises(StageError, match="no data/depth_true"):
        run_stage(depth_stage(eps, tmp_path / "d.zarr", "gt"), progress=False)


def test_kitti_gt_projects_velodyne_into_cam2(tmp_path):
    from exaug.stages.depth import depth_stage

    f = 32.0
    cam = {"model": "pinhole", "width": W, "height": H, "fx": f, "fy": f, "cx": W // 2, "cy": H // 2,
           "mount": {"xyz": [0, 0, 1.65], "rpy": [0, 0, 0]}}
    eps = make_episode_store(tmp_path / "ep.zarr", n_eps=1, frames=3, truth=False, camera=cam, fmt="kitti")
    seq = tmp_path / "kitti" / "ep0"
    (seq / "velodyne").mkdir(parents=True)
    # Tr maps velodyne (x fwd, y left, z up) to cam0 (x right, y down, z fwd); cam2 is 0.5 m left of cam0.
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], float)
    p2 = np.array([[f, 0, 600.0, f * 0.5], [0, f, 180.0, 0], [0, 0, 1, 0]])  # native-size K
    fmt12 = lambda m: " ".join(f"{x:.12e}" for x in m.reshape(-1))  # noqa: E731
    (seq / "calib.txt").write_text(f"P0: {fmt12(p2)}\nP1: {fmt12(p2)}\nP2: {fmt12(p2)}\nP3: {fmt12(p2)}\n"
                                   f"Tr: {fmt12(tr)}\n")
    for i in range(3):
        # One point 8 m ahead on cam2's axis (0.5 m right of cam0 = velodyne y -0.5), one behind it.
        pts = np.array([[8.0, 0.5, 0.0, 1.0], [12.0, 0.5, 0.0, 1.0], [-5, 0, 0, 1]], np.float32)
        pts.tofile(seq / "velodyne" / f"{i:06d}.bin")
    out = tmp_path / "d.zarr"
    run_stage(depth_stage(eps, out, "gt", params={"kitti_root": str(tmp_path / "kitti")}), progress=False)
    ds = DepthStore(out)
    d = np.asarray(ds.data["depth"][0], np.float32)
    assert ds.attrs["sparse"] is True and "velodyne" in ds.attrs["scale_source"]
    assert d[H // 2, W // 2] == 8.0 and np.isfinite(d).sum() == 1  # nearest return wins, one pixel


def test_velodyne_truth_uses_each_sequences_own_intrinsics(tmp_path):
    """KITTI sequences 00-02 and 04-10 have different calibrations: ingest records a camera per
    episode, and each sequence's scans are projected with its own."""
    from exaug.stages.depth import depth_stage

    f = 32.0
    cams = [{"model": "pinhole", "width": W, "height": H, "fx": f, "fy": f, "cx": cx, "cy": H // 2,
             "mount": {"xyz": [0, 0, 1.65], "rpy": [0, 0, 0]}} for cx in (W // 2, W // 2 - 10)]
    eps = make_episode_store(tmp_path / "ep.zarr", n_eps=2, frames=2, truth=False, camera=cams[0], fmt="kitti",
                             episode_cameras=cams)
    tr = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]], float)
    p2 = np.array([[f, 0, 600.0, 0.0], [0, f, 180.0, 0], [0, 0, 1, 0]])
    fmt12 = lambda m: " ".join(f"{x:.12e}" for x in m.reshape(-1))  # noqa: E731
    for e in range(2):
        seq = tmp_path / "kitti" / f"ep{e}"
        (seq / "velodyne").mkdir(parents=True)
        (seq / "calib.txt").write_text(f"P0: {fmt12(p2)}\nP1: {fmt12(p2)}\nP2: {fmt12(p2)}\nP3: {fmt12(p2)}\n"
                                       f"Tr: {fmt12(tr)}\n")
        for i in range(2):
            np.array([[8.0, 0.0, 0.0, 1.0]], np.float32).tofile(seq / "velodyne" / f"{i:06d}.bin")
    out = tmp_path / "d.zarr"
    run_stage(depth_stage(eps, out, "gt", params={"kitti_root": str(tmp_path / "kitti")}), progress=False)
    d = np.asarray(DepthStore(out).data["depth"][:], np.float32)
    for e, cam in enumerate(cams):
        hit = np.argwhere(np.isfinite(d[2 * e]))
        assert hit.tolist() == [[H // 2, cam["cx"]]], f"episode {e} projected with the wrong intrinsics"


# ----------------------------------------------------------------------------
# Training and the selfsup estimator


def _cfg(eps, **kw):
    from exaug.depthnet.train import TrainConfig

    base = dict(episodes=[str(eps)], width=W, height=H, batch=2, steps=2, log_every=1, val_frames=4,
                checkpoint_every=1000)
    base.update(kw)
    return TrainConfig(**base)


def test_train_checkpoint_resume_and_selfsup_store(tmp_path):
    from exaug.depthnet.train import Trainer, load_checkpoint
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "ep.zarr")
    run = tmp_path / "run"
    # The small architecture keeps this fast; resnet18 training runs in the calibrated test.
    res = Trainer(_cfg(eps, arch="small"), run, stream=None).run()
    assert res["steps"] == 2 and np.isfinite(res["last"]["loss"]) and res["frames_per_s"] > 0
    assert str(eps) in res["validation"]  # held-out episode with truth was evaluated
    ck = load_checkpoint(run / "checkpoint.pt")
    assert ck["step"] == 2 and ck["config"]["width"] == W and ck["config"]["pose_weight"] > 0
    with pytest.raises(StageError, match="--resume"):
        Trainer(_cfg(eps), run, stream=None)
    res2 = Trainer(_cfg(eps, steps=3), run, resume=True, stream=None).run()  # arch comes from the checkpoint
    assert res2["steps"] == 3 and res2["trained_steps"] == 1
    log = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert any("frames_per_s" in r for r in log) and any("validation" in r for r in log)

    out = tmp_path / "selfsup.zarr"
    run_stage(depth_stage(eps, out, "selfsup", run / "checkpoint.pt", params={"batch": 4}), progress=False)
    ds = DepthStore(out)
    d = np.asarray(ds.data["depth"][:], np.float32)
    assert d.shape == (16, H, W) and np.isfinite(d).all() and (d >= 0.1 - 1e-3).all()
    assert ds.attrs["metric"] is True and "pose loss" in ds.attrs["scale_source"]
    cam = validate_camera(ds.attrs["camera"])
    assert cam["model"] == "learned" and len(cam["slopes"]) == 16 and cam["mount"]["xyz"] == [0.2, 0, 0.5]


def test_calibrated_camera_training_runs(tmp_path):
    from exaug.depthnet.train import Trainer

    eps = make_episode_store(tmp_path / "ep.zarr")
    res = Trainer(_cfg(eps, camera_mode="calibrated", steps=1), tmp_path / "run", stream=None).run()
    assert np.isfinite(res["last"]["loss"])


#: Two 96x64 lens images side by side (GS lens: both at this test's working size).
DUAL = {"model": "dual_fisheye", "width": 2 * W, "height": H, "fx": 30.0, "fy": 20.0, "cx": (W - 1) / 2,
        "cy": (H - 1) / 2, "cx_rear": W + (W - 1) / 2, "cy_rear": (H - 1) / 2, "k1": 0.0, "k2": 0.0, "k3": 0.0,
        "k4": 0.0, "lens_roll": 0.0, "lens_roll_rear": 0.0, "mount": {"xyz": [0.0, 0, 0.46], "rpy": [0, 0, 0]}}


def test_a_store_of_two_lenses_is_estimated_one_lens_image_at_a_time(tmp_path):
    from exaug.depthnet.infer import DepthPredictor
    from exaug.depthnet.train import Trainer
    from exaug.pipeline.cameras import Camera
    from exaug.stages.depth import depth_stage

    assert Camera.from_manifest(validate_camera(DUAL)).side_by_side_split() == W
    run = tmp_path / "run"
    Trainer(_cfg(make_episode_store(tmp_path / "one.zarr"), arch="small", camera_mode="calibrated", steps=1), run,
            stream=None).run()
    eps = make_episode_store(tmp_path / "dual.zarr", w=2 * W, camera=DUAL, truth=False)
    out = tmp_path / "dual_depth.zarr"
    run_stage(depth_stage(eps, out, "selfsup", run / "checkpoint.pt", params={"batch": 4}), progress=False)
    ds = DepthStore(out)
    d = np.asarray(ds.data["depth"][:], np.float32)
    assert d.shape == (16, H, 2 * W) and ds.attrs["camera"]["model"] == "dual_fisheye"
    # each half is the network's depth of that lens image alone (not of the frame squeezed to one)
    pred = DepthPredictor.from_checkpoint(run / "checkpoint.pt", flip=False)
    rgb = np.asarray(make_store_rgb(eps))
    for cols in (slice(0, W), slice(W, 2 * W)):
        want = pred.predict(rgb[:, :, cols])[0].astype(np.float16).astype(np.float32)
        np.testing.assert_array_equal(d[:, :, cols], want)
    assert not np.array_equal(d[:, :, :W], d[:, :, W:])  # the two lens images differ


def make_store_rgb(path):
    from exaug.pipeline.stores import EpisodeStore

    return EpisodeStore(path).data["rgb"][:]


def test_learned_camera_depth_of_two_lenses_is_refused_with_what_to_do(tmp_path):
    from exaug.depthnet.train import Trainer
    from exaug.stages.depth import depth_stage

    run = tmp_path / "run"
    Trainer(_cfg(make_episode_store(tmp_path / "one.zarr"), arch="small", steps=1), run, stream=None).run()
    eps = make_episode_store(tmp_path / "dual.zarr", w=2 * W, camera=DUAL, truth=False)
    with pytest.raises(StageError, match="lens: front"):
        run_stage(depth_stage(eps, tmp_path / "d.zarr", "selfsup", run / "checkpoint.pt"), progress=False)


def test_depth_cli_errors_and_gt(tmp_path):
    from click.testing import CliRunner

    from exaug.stages.depth import depth_cmd

    eps = make_episode_store(tmp_path / "ep.zarr")
    r = CliRunner().invoke(depth_cmd, ["--estimator", "selfsup", "--episodes", str(eps), "--out",
                                       str(tmp_path / "d.zarr")])
    assert r.exit_code == 1 and "--checkpoint" in r.output
    (tmp_path / "weights").mkdir()
    r = CliRunner().invoke(depth_cmd, ["--estimator", "exaug-official", "--episodes", str(eps), "--out",
                                       str(tmp_path / "d.zarr"), "--weights-dir", str(tmp_path / "weights")])
    assert r.exit_code == 1 and "encoder.pth" in r.output
    # an output inside an input folder would change that input's fingerprint (and could destroy it)
    r = CliRunner().invoke(depth_cmd, ["--estimator", "exaug-official", "--episodes", str(eps), "--out",
                                       str(tmp_path / "d.zarr"), "--weights-dir", str(tmp_path)])
    assert r.exit_code == 2 and "lies inside the input" in r.output
    r = CliRunner().invoke(depth_cmd, ["--episodes", str(eps), "--out", str(tmp_path / "g.zarr")])
    assert r.exit_code == 0, r.output
    assert "metric: True" in r.output


# ----------------------------------------------------------------------------
# Speed paths, the small architecture, the pose scale


def _random_bn(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial BatchNorm statistics, so folding them into the convolutions is exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(0.1 * torch.randn(n, generator=g))
            m.running_var.copy_(0.5 + torch.rand(n, generator=g))
            m.weight.data.copy_(0.5 + torch.rand(n, generator=g))
            m.bias.data.copy_(0.1 * torch.randn(n, generator=g))


@pytest.mark.parametrize("arch", ["resnet18", "small"])
def test_fused_inference_equals_the_modules(arch):
    from exaug.depthnet.infer import DepthPredictor
    from exaug.depthnet.resnet import arch_width

    torch.manual_seed(0)
    wm = arch_width(arch)
    enc = ResnetEncoder(18, width_mult=wm)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16, width_mult=wm)
    _random_bn(enc)
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    rgb = np.random.default_rng(0).integers(0, 255, (2, H, W, 3), dtype=np.uint8)
    d_ref, c_ref = DepthPredictor(enc, dec, (W, H), flip=False, optimize="eager").predict(rgb)
    d_fus, c_fus = DepthPredictor(enc, dec, (W, H), flip=False, optimize="fused").predict(rgb)
    assert np.allclose(d_fus, d_ref, rtol=1e-4, atol=1e-5)
    assert np.allclose(c_fus["drops"], c_ref["drops"], atol=1e-5)
    # The loaded modules keep their layout (official keys load and save unchanged).
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items())
    assert "encoder.bn1.running_var" in enc.state_dict()
    # Flip averaging: the mean of the depth of the frame and of its mirror image mirrored back.
    d_flip, _ = DepthPredictor(enc, dec, (W, H), flip=True).predict(rgb)
    d_mir, _ = DepthPredictor(enc, dec, (W, H), flip=False).predict(rgb[:, :, ::-1])
    disp = lambda d: 1.0 / d  # noqa: E731 - averaging happens in disparity
    assert np.allclose(disp(d_flip), 0.5 * (disp(d_ref) + disp(d_mir[:, :, ::-1])), rtol=1e-4)


def test_jit_inference_equals_the_modules():
    """The TorchScript path traces the fused encoder with the modules' decoder (a trace does not follow
    the inference decoder's writes into views: it gave other values), at 416x128 (TorchScript has no
    adaptive pooling for the camera head's other sizes)."""
    from exaug.depthnet.infer import DepthPredictor

    torch.manual_seed(0)
    enc = ResnetEncoder(18, width_mult=0.5)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16, width_mult=0.5)
    rgb = np.random.default_rng(0).integers(0, 255, (1, 128, 416, 3), dtype=np.uint8)
    d_ref, _ = DepthPredictor(enc, dec, flip=False, optimize="eager").predict(rgb)
    d_jit, _ = DepthPredictor(enc, dec, flip=False, optimize="jit").predict(rgb)
    assert np.allclose(d_jit, d_ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("arch", ["resnet18", "small"])
def test_the_inference_decoder_gives_the_decoders_own_values_bit_for_bit(arch):
    """The fused path's decoder (ELU written into the padded tensor, upsample + skip + pad in one
    pass) moves the same values as the modules' pad, cat and upsample: the same bits, so the depth
    stage's bytes do not change with it."""
    from exaug.depthnet.infer import _InferenceDecoder
    from exaug.depthnet.resnet import arch_width

    torch.manual_seed(1)
    wm = arch_width(arch)
    enc = ResnetEncoder(18, width_mult=wm).eval()
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16, width_mult=wm).eval()
    x = torch.rand(2, 3, H, W).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        feats = [f.contiguous(memory_format=torch.channels_last) for f in enc(x)]
        want = dec(feats, compute_scales=[0, 2])
        got = _InferenceDecoder(dec)(feats, compute_scales=[0, 2])
    assert set(got[0]) == set(want[0]) == {("disp", 0), ("disp", 2)}
    for k in want[0]:
        assert torch.equal(got[0][k], want[0][k]), k
    for a, b in zip(got[1:], want[1:]):
        assert torch.equal(a, b)


def test_the_stage_bench_times_the_stage_its_network_and_sgemm_in_the_same_rounds():
    from exaug.pipeline.machine import memory_gbps, sgemm_gflops
    from exaug.stages.depth import stage_bench

    assert sgemm_gflops(1, n=128, repeats=1) > 0 and memory_gbps(mib=4, repeats=1) > 0
    f = stage_bench(batch=2, frames=2, rounds=1, arch="small")
    assert f["depth_stage_frames"] == 2 and f["depth_gflop_per_frame"] > 0
    for k in ("depth_stage_fps", "depth_network_fps", "depth_stage_vs_network", "depth_infer_vs_sgemm"):
        assert f[k] > 0, k


def test_small_arch_trains_exports_under_20_mb_and_serves(tmp_path):
    from exaug.depthnet.infer import DepthPredictor
    from exaug.depthnet.train import Trainer, load_checkpoint
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "ep.zarr")
    run = tmp_path / "run"
    res = Trainer(_cfg(eps, arch="small", photo_res="native", camera_mode="calibrated", steps=1), run,
                  stream=None).run()
    assert np.isfinite(res["last"]["loss"])
    model = run / "model.pt"
    # Parameter counts do not depend on the image size: this is the shipped file's size.
    assert model.stat().st_size <= 20_000_000
    ck = load_checkpoint(model)
    assert ck["inference_only"] and "optimizer" not in ck and "pose" not in ck
    assert ck["config"]["episodes"] == ["../ep.zarr"]  # no absolute paths in a shippable file
    assert all(v.dtype == torch.float16 for v in ck["encoder"].values() if v.is_floating_point())
    p = DepthPredictor.from_checkpoint(model)
    assert p.encoder.num_ch_enc == [32, 32, 64, 128, 256]
    d, _ = p.predict(np.zeros((1, H, W, 3), np.uint8))
    assert d.shape == (1, H, W) and np.isfinite(d).all()
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "checkpoint.pt").write_bytes(model.read_bytes())
    with pytest.raises(StageError, match="cannot be resumed"):
        Trainer(_cfg(eps, steps=2), tmp_path / "y", resume=True, stream=None)
    # selfsup depth stage on the exported model: calibrated camera, no flip by default.
    out = tmp_path / "s.zarr"
    stage = depth_stage(eps, out, "selfsup", model)
    assert stage.flip is False and depth_stage(eps, out, "exaug-official", tmp_path).flip is True
    run_stage(stage, progress=False)
    ds = DepthStore(out)
    assert ds.attrs["metric"] is True and ds.attrs["camera"]["model"] == "pinhole"


def test_pose_translation_starts_at_the_odometry_step(tmp_path):
    from exaug.depthnet.train import Trainer

    eps = make_episode_store(tmp_path / "ep.zarr")  # drives 0.2 m forward per frame
    tr = Trainer(_cfg(eps, arch="small"), tmp_path / "run", stream=None)
    assert np.allclose(tr.t_init, [0.0, 0.0, -0.2], atol=1e-9)  # the scene comes 0.2 m closer
    [(d, rows)] = tr.sample()  # one store: one group
    x = torch.from_numpy(d.rgb[rows[:, [1, 2]]]).permute(0, 1, 4, 2, 3).float().div(255.0)
    with torch.no_grad():
        T, _, t = tr.model.pose(x.reshape(x.shape[0], 6, H, W))
    assert torch.allclose(t.reshape(-1, 3), torch.tensor([0.0, 0.0, -0.2]), atol=0.03)
    # Without the initialisation a monodepth2 pose net starts at ~0 m (the first shift's finding).
    tr0 = Trainer(_cfg(eps, arch="small", pose_t_init=False, pose_t_scale=0.01), tmp_path / "run0", stream=None)
    with torch.no_grad():
        _, _, t0 = tr0.model.pose(x.reshape(x.shape[0], 6, H, W))
    assert t0.abs().max() < 0.05


def test_init_depth_starts_the_disparity_heads_at_that_depth(tmp_path):
    from exaug.depthnet.train import Trainer

    eps = make_episode_store(tmp_path / "ep.zarr")
    tr = Trainer(_cfg(eps, arch="small", init_depth=5.0), tmp_path / "run", stream=None)
    x = torch.from_numpy(tr.data[0].rgb[:2]).permute(0, 3, 1, 2).float().div(255.0)
    with torch.no_grad():
        outputs, *_ = tr.model.decoder(tr.model.encoder(x))
    for s in (0, 1, 2, 3):
        _, depth = disp_to_depth(outputs[("disp", s)], 0.1, 100.0)
        assert 3.5 < float(depth.median()) < 7.0, s


def test_training_is_reproducible_from_the_seed(tmp_path):
    from exaug.depthnet.train import PRESETS, Trainer, load_checkpoint

    eps = make_episode_store(tmp_path / "ep.zarr")
    preset = {k: v for k, v in PRESETS["demo"].items() if k not in ("steps", "val_every", "log_every",
                                                                     "checkpoint_every", "batch")}
    states = []
    for name in ("a", "b"):
        Trainer(_cfg(eps, **{**preset, "steps": 2}), tmp_path / name, stream=None).run()
        states.append(load_checkpoint(tmp_path / name / "model.pt")["decoder"])
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_depth_train_preset_demo_says_how_to_make_its_stores(tmp_path, monkeypatch):
    from click.testing import CliRunner

    from exaug.stages.depth_train import depth_train_cmd

    monkeypatch.chdir(tmp_path)  # no out/demo/episodes here
    r = CliRunner().invoke(depth_train_cmd, ["--preset", "demo", "--out", str(tmp_path / "run")])
    assert r.exit_code == 1 and "out/depth_train/episodes/gs.zarr" in r.output and "runs/depth_train.yaml" in r.output
    r = CliRunner().invoke(depth_train_cmd, ["--out", str(tmp_path / "run")])
    assert r.exit_code == 1 and "--episodes" in r.output


def test_batches_mix_the_stores(tmp_path):
    """BatchNorm sees the dataset mixture in training that its running statistics hold at inference."""
    from exaug.depthnet.train import Trainer

    a = make_episode_store(tmp_path / "a.zarr")
    b = make_episode_store(tmp_path / "b.zarr", frames=12)
    tr = Trainer(_cfg(a, episodes=[str(a), str(b)], batch=6, arch="small"), tmp_path / "run", stream=None)
    batches = [tr.sample() for _ in range(20)]
    assert all(sum(len(rows) for _, rows in g) == 6 for g in batches)
    assert any(len(g) == 2 for g in batches)
    for g in batches:
        for d, rows in g:
            assert {tuple(r) for r in rows} <= {tuple(r) for r in d.triplets("train")}
    out = tr.losses(batches[0])
    assert np.isfinite(float(out["loss"].detach()))


def test_target_baseline_picks_each_stores_stride(tmp_path):
    from exaug.depthnet.train import EpisodeFrames

    eps = make_episode_store(tmp_path / "ep.zarr")  # 0.2 m per frame
    assert EpisodeFrames(eps, _cfg(eps)).stride == 1
    d = EpisodeFrames(eps, _cfg(eps, target_baseline=0.6))
    assert d.stride == 3
    assert (np.diff(d.triplets("train"), axis=1) == 3).all()
    assert EpisodeFrames(eps, _cfg(eps, target_baseline=0.6, frame_stride=4)).stride == 4  # a minimum


@pytest.mark.parametrize("source", ["odometry", "residual"])
def test_odometry_pose_sources_train_metric_depth_stores(tmp_path, source):
    from exaug.depthnet.train import Trainer
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "demo" / "episodes" / "tiny.zarr")
    run = tmp_path / "run"
    tr = Trainer(_cfg(eps, arch="small", camera_mode="calibrated", pose_source=source, steps=1), run, stream=None)
    out = tr.losses(tr.sample(), train=False)
    # odometry warps with the odometry itself; residual starts there (identity correction).
    assert out["t_pred"] == pytest.approx(out["t_odo"], abs=0.02)
    assert out["pose"] < (1e-9 if source == "odometry" else 0.05)
    tr.run()
    store = tmp_path / "demo" / "depth" / "tiny" / "selfsup.zarr"  # where exaug run puts it
    run_stage(depth_stage(eps, store, "selfsup", run / "model.pt", params={"batch": 4}), progress=False)
    attrs = DepthStore(store).attrs
    assert attrs["metric"] is True and "metric odometry" in attrs["scale_source"]
    # The quality table of a run folder finds it (python -m exaug.depthnet.metrics --run, make bench).
    pairs = run_pairs(tmp_path / "demo")
    assert pairs == {"tiny/selfsup": (store, eps)}
    q = depth_quality(pairs)
    assert q["results"]["tiny/selfsup"]["frames"] == 8 and "| tiny/selfsup | metric | 8 |" in q["markdown"]


def test_unknown_pose_source_is_refused(tmp_path):
    from exaug.depthnet.train import Trainer

    eps = make_episode_store(tmp_path / "ep.zarr")
    with pytest.raises(StageError, match="pose_source must be one of net, odometry, residual"):
        Trainer(_cfg(eps, pose_source="gps"), tmp_path / "run", stream=None)


def test_resume_refuses_a_checkpoint_trained_with_other_settings(tmp_path):
    """make depth-train resumes whatever out/depth-train holds: a stale run must not be shipped."""
    from exaug.stages.depth_train import train_depth

    eps = make_episode_store(tmp_path / "ep.zarr")
    run = tmp_path / "run"
    opts = dict(arch="small", batch=2, steps=1, log_every=1, val_frames=4, pose_source="net")
    train_depth([eps], run, device="cpu", **opts)
    with pytest.raises(StageError, match=r"pose_source='net'.*asks for pose_source='residual'.*another --out"):
        train_depth([eps], run, resume=True, device="cpu", **{**opts, "steps": 2, "pose_source": "residual"})
    other = make_episode_store(tmp_path / "other.zarr")
    with pytest.raises(StageError, match="episodes="):
        train_depth([other], run, resume=True, device="cpu", **{**opts, "steps": 2})
    s = train_depth([eps], run, resume=True, device="cpu", **{**opts, "steps": 2})  # same settings, longer
    assert s["steps"] == 2 and s["trained_steps"] == 1


def test_residual_pose_source_without_the_pose_loss_is_not_metric(tmp_path):
    from exaug.depthnet.train import Trainer
    from exaug.stages.depth import depth_stage

    eps = make_episode_store(tmp_path / "ep.zarr")
    Trainer(_cfg(eps, arch="small", pose_source="residual", pose_weight=0.0, steps=1), tmp_path / "run",
            stream=None).run()
    store = tmp_path / "d.zarr"
    run_stage(depth_stage(eps, store, "selfsup", tmp_path / "run" / "model.pt", params={"batch": 4}), progress=False)
    assert DepthStore(store).attrs["metric"] is False


def test_depth_train_refuses_a_store_of_two_lenses_saying_which_lens_to_ingest(tmp_path):
    from exaug.depthnet.train import Trainer

    eps = make_episode_store(tmp_path / "dual.zarr", w=2 * W, camera=DUAL)
    with pytest.raises(StageError, match="lens: front"):
        Trainer(_cfg(eps), tmp_path / "run", stream=None)
