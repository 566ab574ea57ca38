"""DVMPC (trainer/dvmpc): its networks, losses, training (phases, freezing, resume) and the
evaluation / navigation contract it shares with the ExAug policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from run_fixtures import write_recon_dataset

from exaug.trainer.dvmpc import train as dvt
from exaug.trainer.dvmpc.data import SequenceDataset, free_ahead
from exaug.trainer.dvmpc.losses import j_img, j_ref, j_trav, mpc_objective, step_weights
from exaug.trainer.dvmpc.networks import DVMPCPolicy, PoliNet, Predictor, Traversability
from exaug.trainer.synthetic import write_synthetic_shard

W, H = 32, 16


def panorama(pose: np.ndarray, k: float = 16.0) -> np.ndarray:
    """A 360-degree toy world: the view is a texture of the azimuth, shifted by k px per radian of
    yaw, so the next view follows from the current one and the turn that was commanded."""
    u = np.arange(W)[None, :] + k * pose[:, 2:3]
    az = 2 * np.pi * u / W
    img = np.zeros((len(pose), H, W, 3))
    for c, (f, ph) in enumerate(((1, 0.0), (2, 1.0), (3, 2.0))):
        img[..., c] = (0.5 + 0.4 * np.sin(f * az + ph))[:, None, :] * np.linspace(0.6, 1.0, H)[None, :, None]
    return (img * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def toy_shard(tmp_path_factory):
    d = tmp_path_factory.mktemp("dvmpc")
    return write_synthetic_shard(d / "gs.zarr", episodes=4, frames=40, size=(W, H), image_fn=panorama)


def tiny_config(shard, **over) -> dict:
    cfg = {"shards": [str(shard)], "steps": {"predictor": 60, "traversability": 10, "policy": 12}, "batch_size": 8,
           "model": {"width": 0.25, "levels": 2, "hidden": 32}, "workers": 0, "log_every": 5,
           "checkpoint_every": 5, "fidelity_samples": 16, "picture_samples": 2}
    cfg.update(over)
    return cfg


def small_policy(n=8) -> DVMPCPolicy:
    torch.manual_seed(0)
    return DVMPCPolicy(Predictor(n_steps=n, width=0.25, levels=2), Traversability(width=0.25, levels=3),
                       PoliNet(n_steps=n, width=0.25, levels=3, hidden=16, w_max=1.5))


def test_network_shapes_and_gradients():
    B, N = 2, 8
    m = small_policy(N)
    img = torch.randint(0, 256, (B, 3, H, W), dtype=torch.uint8)
    vel = torch.rand(B, N, 2)
    pred = m.predictor(img, vel, torch.full((B,), 0.5))
    assert pred.shape == (B, N, 3, H, W) and pred.min() >= 0 and pred.max() <= 1
    t = m.traversability(pred)
    assert t.shape == (B, N) and ((t > 0) & (t < 1)).all()
    v = m.polinet(img, img, torch.full((B,), 0.5))
    assert v.shape == (B, N, 2)
    assert (v[..., 0] >= 0).all() and (v[..., 0] <= 0.5).all() and (v[..., 1].abs() <= 1.5).all()
    for net, loss in ((m.predictor, pred.mean()), (m.traversability, t.mean()), (m.polinet, v.sum())):
        net.zero_grad()
        loss.backward(retain_graph=True)
        grads = [p.grad for p in net.parameters()]
        assert all(g is not None and torch.isfinite(g).all() for g in grads)
        assert any(g.abs().sum() > 0 for g in grads)
    # An odd size the encoder cannot halve evenly still predicts views of the input's size.
    assert m.predictor(torch.rand(1, 3, 15, 30), vel[:1], torch.tensor([0.5])).shape == (1, N, 3, 15, 30)


def test_predictor_starts_as_copy_and_policy_output_contract():
    m = small_policy().eval()
    img = torch.rand(1, 3, H, W)
    pred = m.predictor(img, torch.zeros(1, 8, 2), torch.tensor([0.5]))
    # untrained: zero flow, mask on the warped view (sigmoid(3) = 0.95 of it)
    assert (pred[0, 0] - img[0]).abs().mean() < 0.05
    out = m(img, img, torch.tensor([0.35]), torch.tensor([0.2]), torch.tensor([0.4]), torch.tensor([0.5]))
    assert out["trav"] is None  # no traversability head: PTA is "-"
    assert out["safety_trav"].shape == (1, 8)
    assert out["vel"][..., 1].abs().max() <= 0.2 + 1e-6  # w clipped to the robot's w_l
    assert out["waypoints"].shape == (1, 8, 3)


def test_losses_by_hand():
    assert torch.allclose(step_weights(3), torch.tensor([1 / 6, 2 / 6, 3 / 6]))
    goal = torch.zeros(1, 3, 2, 2)
    pred = torch.stack([torch.full((3, 2, 2), x) for x in (0.6, 0.3, 0.0)])[None]  # errors 0.6, 0.3, 0
    assert j_img(pred, goal).item() == pytest.approx(0.6 / 6 + 0.3 * 2 / 6)
    assert j_trav(torch.tensor([[1.0, 0.5], [0.0, 1.0]])).item() == pytest.approx(0.375)
    vel = torch.tensor([[[0.5, 1.0], [0.0, 0.0]]])
    ref = torch.tensor([[[0.25, 0.0], [0.0, 0.5]]])
    # ((0.25 / 0.5)^2 + (1 / 2)^2 + 0 + (0.5 / 2)^2) / 2 steps
    assert j_ref(vel, ref, torch.tensor([0.5]), 2.0).item() == pytest.approx((0.25 + 0.25 + 0.0625) / 2)
    t = mpc_objective(pred, goal, torch.ones(1, 3), vel, ref, torch.tensor([0.5]), 2.0, k_t=0.1, k_r=0.5)
    assert t["total"].item() == pytest.approx(t["img"].item() + 0.5 * t["ref"].item())


def test_sequence_samples_follow_the_recording(toy_shard):
    ds = SequenceDataset([toy_shard], n_steps=8, length=20, seed=3)
    ix = ds.index[0]
    for i in range(20):
        s = ds[i]
        c, fut = int(s["frame_c"]), s["frames"].numpy()
        assert (np.diff(fut) >= 0).all() and fut[0] > c
        ep = next(b for a, b in ix.ranges if a <= c < b)
        assert fut[-1] < ep  # never past the episode
        # the view of step i is the frame nearest t_c + i dt
        want = ix.time[c] + np.arange(1, 9) * ix.dt
        assert np.abs(ix.time[fut] - want).max() <= 0.5 / ix.rate + 1e-9
        assert torch.equal(s["future"][0], torch.from_numpy(panorama(ix.pose[fut[:1]])[0].transpose(2, 0, 1)))


def test_free_ahead_labels():
    pts = torch.tensor([[[0.6, 0.0, 0.3], [0.0, 0.0, 0.0]], [[0.6, 0.5, 0.3], [0.0, 0.0, 0.0]]])
    batch = {"cloud_points": pts, "cloud_valid": torch.tensor([[True, False], [True, False]]),
             "band": torch.tensor([[0.2, 0.65], [0.2, 0.65]])}
    # a point 0.6 m ahead is inside the 0.3 m cylinder at 0.5 m ahead; one 0.5 m to the side is not
    assert free_ahead(batch, radius=0.3, ahead=0.5).tolist() == [0.0, 1.0]


def test_predictor_beats_copying_the_current_view(toy_shard, tmp_path):
    cfg = tiny_config(toy_shard, steps={"predictor": 60, "traversability": 1, "policy": 1})
    run = dvt.train_dvmpc(cfg, run_dir=tmp_path / "run", progress=False)
    fid = json.loads((run / "fidelity.json").read_text())
    assert fid["samples"] == 16 and fid["split"] == "test"
    assert fid["psnr"] > fid["psnr_copy"] + 1.0
    assert fid["ssim"] > fid["ssim_copy"]
    assert (run / "predictions.png").is_file()


def test_polinet_gradient_reaches_only_polinet(toy_shard):
    from exaug.trainer.dataset import ShardDataset, collate

    m = small_policy()
    dvt.train_only(m, m.polinet)
    batch = collate([ShardDataset([toy_shard], length=4, seed=0)[i] for i in range(4)])
    before = {k: v.clone() for k, v in m.state_dict().items() if not k.startswith("polinet.")}
    terms = dvt._phase_loss("policy", m, batch, dvt.resolve_config({"shards": [str(toy_shard)]}))
    terms["loss"].backward()
    assert all(p.grad is None for n, p in m.named_parameters() if not n.startswith("polinet."))
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.polinet.parameters())
    # the frozen networks ran in eval mode: their BatchNorm statistics did not move
    after = m.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_resumed_run_equals_uninterrupted(toy_shard, tmp_path, monkeypatch):
    cfg = tiny_config(toy_shard, steps={"predictor": 8, "traversability": 6, "policy": 8}, fidelity_samples=1)
    a = dvt.train_dvmpc(cfg, run_dir=tmp_path / "a", progress=False)

    class Killed(Exception):
        pass

    kills = [("predictor", 7), ("policy", 3)]

    def kill(phase, step):
        if kills and (phase, step) == kills[0]:
            kills.pop(0)
            raise Killed

    monkeypatch.setattr(dvt, "_after_step", kill)
    for _ in range(2):
        with pytest.raises(Killed):
            dvt.train_dvmpc(cfg, run_dir=tmp_path / "b", progress=False)
    b = dvt.train_dvmpc(cfg, run_dir=tmp_path / "b", progress=False)

    def logged(run):
        return [(r["phase"], r["step"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]

    assert logged(b) == logged(a)  # each step once: the killed runs' lines past a checkpoint are gone
    sa = torch.load(a / "model.pt", weights_only=False)["model"]
    sb = torch.load(b / "model.pt", weights_only=False)["model"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    # ... and the policy phase left the frozen networks exactly as their phases ended
    pred = torch.load(b / "checkpoints" / "predictor.pt", weights_only=False)["model"]
    assert all(torch.equal(pred[k], sb["predictor." + k]) for k in pred)


def test_evaluation_and_navigator_run_dvmpc_unchanged(toy_shard, tmp_path):
    from exaug.navigation.navigator import Conditioning
    from exaug.navigation.trained_policy import TrainedPolicy
    from exaug.trainer.evaluate import evaluate

    cfg = tiny_config(toy_shard, steps={"predictor": 2, "traversability": 2, "policy": 2}, fidelity_samples=2)
    run = dvt.train_dvmpc(cfg, run_dir=tmp_path / "run", progress=False)
    res = evaluate({"out": str(tmp_path / "eval"), "shards": [str(toy_shard)], "samples": 16,
                    "robot": {"radius": 0.35, "w_max": 0.8},
                    "methods": [{"label": "DVMPC", "run": str(run)}]})
    row = res["table_a"][0]
    assert row["pta"] is None and row["pga"] is not None and row["j_dagger"] is not None
    pol = TrainedPolicy(run)
    img = panorama(np.zeros((1, 3)))[0]
    out = pol.predict(pol.prepare(img), [pol.prepare(img)] * 3, Conditioning(0.35, 0.35, 0.8, 0.4, 0.5))
    assert out["vel"].shape == (3, 8, 2) and out["trav"].shape == (3, 8)  # its own safety signal
    assert pol.has_trav


def test_bad_settings_name_the_key():
    from exaug.pipeline.manifests import ManifestError

    with pytest.raises(ManifestError, match="steps.predictr"):
        dvt.validate_settings({"steps": {"predictr": 3}}, "run.yaml", "experiments.dvmpc.")
    with pytest.raises(ManifestError, match="experiments.dvmpc.batch_size"):
        dvt.validate_settings({"batch_size": 0}, "run.yaml", "experiments.dvmpc.")


def write_run(root, experiments: str):
    from pathlib import Path

    manifests = Path(__file__).resolve().parents[1] / "manifests"
    write_recon_dataset(root / "m")
    run = root / "m" / "run.yaml"
    run.write_text(f"""\
out: ../out
datasets: [recon.yaml]
target_cameras: [{manifests}/cameras/realsense_d435i.yaml]
params:
  train: {{image_size: 32, workers: 0}}
experiments:
  robot: {manifests}/robots/vizbot.yaml
{experiments.format(m=manifests)}
""")
    return run


TABLE_A = """\
  table_a: {{train_camera: realsense_d435i, eval_camera: {m}/cameras/vizbot_spherical.yaml,
             imitation_datasets: [recon]}}
"""


def test_run_manifest_gives_dvmpc_a_table_row_and_a_closed_loop(tmp_path):
    from exaug.app import build_plan
    from exaug.experiments.schemas import load_run_manifest

    exp = TABLE_A + """\
  dvmpc: {{steps: {{predictor: 5}}}}
  closed_loop: {{robot: {m}/robots/vizbot.yaml, camera: {m}/cameras/vizbot_spherical.yaml,
                 policies: [dvmpc], baselines: [], settings: {{kinds: [gs], envs_per_kind: 1, trials: 1}}}}
"""
    plan = build_plan(load_run_manifest(write_run(tmp_path, exp)))
    (st,) = [s for s in plan.stages if s.label == "train:dvmpc"]
    assert set(st.inputs) == {"shard:source/recon"}  # raw views of the imitation datasets, not augmented
    assert st.config["dvmpc"] == {"image_size": 32, "workers": 0, "steps": {"predictor": 5}}
    (ev,) = [s for s in plan.stages if s.name == "evaluate"]
    assert [m["label"] for m in ev.config["methods"]][:3] == ["Random", "Imitation Learning", "DVMPC"]
    assert ev.inputs["policy:dvmpc"].producer is st
    (nav,) = [s for s in plan.stages if s.out.parent.name == "closed_loop" and s.out.name == "dvmpc"]
    assert nav.inputs["policy"].producer is st


@pytest.mark.parametrize("exp, key", [
    (TABLE_A + "  dvmpc: {{stepz: 1}}\n", "experiments.dvmpc.stepz"),
    (TABLE_A + "  dvmpc: {{weights: {{k_t: -1}}}}\n", "experiments.dvmpc.weights.k_t"),
    ("  dvmpc: {{}}\n", "experiments.dvmpc"),  # neither a Table I[a] row nor a closed loop
    (TABLE_A + "  closed_loop: {{robot: {m}/robots/vizbot.yaml, camera: {m}/cameras/vizbot_spherical.yaml, "
     "policies: [dvmpc]}}\n", "experiments.closed_loop.policies"),  # no experiments.dvmpc
])
def test_bad_dvmpc_experiments_name_file_and_key(tmp_path, exp, key):
    from exaug.app import build_plan
    from exaug.experiments.schemas import load_run_manifest
    from exaug.pipeline.manifests import ManifestError

    with pytest.raises(ManifestError, match=key.replace(".", r"\.")):
        build_plan(load_run_manifest(write_run(tmp_path, exp)))


CLOSED_LOOPS = """\
  closed_loops:
    cams:
      table: cameras
      robot: {m}/robots/vizbot.yaml
      settings: {{kinds: [gs], envs_per_kind: 1, trials: 1}}
      pairs: [{{camera: {m}/cameras/vizbot_spherical.yaml, label: spherical, policies: {{dv: dvmpc}}}}]
"""


def test_closed_loop_experiments_drive_the_runs_dvmpc(tmp_path):
    from exaug.app import build_plan
    from exaug.experiments.schemas import load_run_manifest
    from exaug.pipeline.manifests import ManifestError

    plan = build_plan(load_run_manifest(write_run(tmp_path, TABLE_A + "  dvmpc: {{}}\n" + CLOSED_LOOPS)))
    (st,) = [s for s in plan.stages if s.label == "train:dvmpc"]
    navs = [s for s in plan.stages if s.name == "navigate" and "policy" in s.inputs]
    assert navs and all(s.inputs["policy"].producer is st for s in navs)
    with pytest.raises(ManifestError, match="experiments.dvmpc"):
        build_plan(load_run_manifest(write_run(tmp_path / "no", TABLE_A + CLOSED_LOOPS)))
    # a closed-loop-only run trains DVMPC on the source views all the same
    plan = build_plan(load_run_manifest(write_run(tmp_path / "cl", "  dvmpc: {{}}\n" + CLOSED_LOOPS)))
    (st,) = [s for s in plan.stages if s.label == "train:dvmpc"]
    assert set(st.inputs) == {"shard:source/recon"}
    assert not [s for s in plan.stages if s.name == "evaluate"]
