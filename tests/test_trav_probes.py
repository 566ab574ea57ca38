"""Traversability probes (beyond the paper, issue 22): probe arcs that the traversability head
learns to score against their own t_gt, so that t_1 can fall when the robot drives at an obstacle."""

from __future__ import annotations

import json

import pytest
import torch

from exaug.pipeline.manifests import ManifestError
from exaug.trainer.dataset import ShardDataset, collate
from exaug.trainer.objective import objective
from exaug.trainer.policy import Policy, policy_inputs
from exaug.trainer.synthetic import write_synthetic_shard


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    return write_synthetic_shard(tmp_path_factory.mktemp("probes") / "gs.zarr", episodes=3, frames=40,
                                 size=(32, 32), with_truth=False)


def test_probe_arcs_keep_to_the_robots_limits_and_leave_the_papers_samples_unchanged(shard):
    kw = dict(n_steps=4, length=100, seed=5, split="all", radius_range=(0.0, 0.6))
    paper = ShardDataset([shard], **kw)
    probed = ShardDataset([shard], trav_probes=6, **kw)
    for i in range(20):
        a, b = probed[i], paper[i]
        assert set(a) - set(b) == {"probe_vel"}
        assert all(torch.equal(a[k], b[k]) for k in b)  # the paper's draw is kept
        pv = a["probe_vel"]
        assert pv.shape == (6, 4, 2) and pv.dtype == torch.float32
        assert (pv[..., 0] >= 0).all() and (pv[..., 0] <= a["v_max"] + 1e-6).all()
        assert (pv[..., 1].abs() <= a["w_limit"] + 1e-6).all()
        assert torch.equal(pv, pv[:, :1].expand_as(pv))  # one (v, w) held over the steps: an arc
    again = ShardDataset([shard], trav_probes=6, **kw)
    assert all(torch.equal(probed[i]["probe_vel"], again[i]["probe_vel"]) for i in range(10))
    spread = torch.cat([probed[i]["probe_vel"][:, 0] for i in range(50)])
    assert spread[:, 1].min() < -0.3 * float(probed[0]["w_limit"]) and spread[:, 1].max() > 0.0


def _wall_batch():
    """One sample, the robot 0.8 m before a wall across its path (points at x = 1.0 m, body height)."""
    y = torch.linspace(-2.0, 2.0, 81)
    pts = torch.stack([torch.full_like(y, 1.0), y, torch.full_like(y, 0.4)], dim=1)[None]
    return {"goal_pose": torch.tensor([[0.5, 0.0, 0.0]]), "cloud_points": pts,
            "cloud_weights": torch.full(pts.shape[:2], 0.01), "cloud_valid": torch.ones(pts.shape[:2], dtype=torch.bool),
            "band": torch.tensor([[0.1, 0.6]]), "radius": torch.tensor([0.3])}


def test_probes_into_an_obstacle_are_negatives_and_join_the_objective():
    b = _wall_batch()
    # own waypoints stop short of the wall; probe 0 drives straight into it, probe 1 stands still
    wp = torch.tensor([[[0.1 * (i + 1), 0.0, 0.0] for i in range(4)]])
    probes = torch.tensor([[[[0.3 * (i + 1), 0.0, 0.0] for i in range(4)], [[0.0, 0.0, 0.0]] * 4]])
    t_own, t_probe = torch.full((1, 4), 0.9), torch.full((1, 2, 4), 0.9, requires_grad=True)
    out = {"vel": torch.zeros(1, 4, 2), "waypoints": wp, "trav": t_own,
           "probe_waypoints": probes, "trav_probe": t_probe}
    terms = objective(out, b)
    paper = objective({k: out[k] for k in ("vel", "waypoints", "trav")}, b)
    # the own waypoints (x <= 0.4 m) keep 0.6 m from the wall: the paper's t_gt is all 1
    assert terms["trav_gt"].tolist() == [[1.0] * 4]
    # probe 0's waypoints at 0.3, 0.6, 0.9, 1.2 m: within r_s' = 0.3 m of the wall from 0.9 m on
    assert terms["trav_probe_gt"].tolist() == [[[1.0, 1.0, 0.0, 0.0], [1.0] * 4]]
    assert float(terms["trav_probe_neg"]) == pytest.approx(2 / 8)
    want = ((terms["trav_probe_gt"] - 0.9) ** 2).sum(dim=2).mean()
    assert float(terms["trav_probe"].detach()) == pytest.approx(float(want))
    assert float(terms["total"].detach()) == pytest.approx(float(paper["total"]) + 0.25 * float(want))
    terms["total"].backward()
    g = t_probe.grad[0, 0]
    assert (g[2:] > 0).all() and (g[:2] < 0).all()  # pushed down where blocked, up where free


def test_policy_scores_probes_with_its_own_traversability_head(shard):
    torch.manual_seed(0)
    net = Policy(n_steps=4, width=0.25, hidden=16, cond="scales").eval()
    ds = ShardDataset([shard], n_steps=4, length=8, seed=0, split="all", trav_probes=3)
    b = collate([ds[i] for i in range(4)])
    with torch.no_grad():
        out = net(**policy_inputs(b))
        plain = net(**{k: v for k, v in policy_inputs(b).items() if k != "probe_vel"})
    assert torch.equal(out["trav"], plain["trav"]) and torch.equal(out["waypoints"], plain["waypoints"])
    assert out["trav_probe"].shape == (4, 3, 4) and out["probe_waypoints"].shape == (4, 3, 4, 3)
    # a probe equal to the policy's own velocities gets the policy's own traversability
    b2 = dict(b, probe_vel=plain["vel"][:, None].expand(4, 3, 4, 2).contiguous())
    with torch.no_grad():
        same = net(**policy_inputs(b2))
    assert torch.allclose(same["trav_probe"], plain["trav"][:, None].expand(4, 3, 4), atol=1e-6)
    assert torch.allclose(same["probe_waypoints"][:, 0], plain["waypoints"], atol=1e-6)
    # the head without probes: an imitation policy (no traversability head) ignores them
    im = Policy(n_steps=4, width=0.25, hidden=16, predict_trav=False).eval()
    with torch.no_grad():
        assert "trav_probe" not in im(**policy_inputs(b))


def test_training_with_probes_adds_their_term_to_j_and_logs_their_negatives(shard, tmp_path):
    from exaug.trainer.train import train

    cfg = {"out": str(tmp_path / "run"), "shards": [str(shard)], "steps": 4, "batch_size": 4, "image_size": [32, 32],
           "model": {"width": 0.25, "hidden": 32}, "workers": 0, "log_every": 2, "checkpoint_every": 4,
           "trav_probes": 3}
    run = train(cfg, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    for r in lines:
        assert r["total"] == pytest.approx(r["pose"] + 5e3 * r["geo"] + 0.025 * r["diff"]
                                           + 0.25 * (r["trav"] + r["trav_probe"]), rel=1e-5)
        assert 0.0 <= r["trav_probe_neg"] <= 1.0
    assert json.loads((run / "train.json").read_text())["learning_key"]["trav_probes"] == 3
    with pytest.raises(ManifestError, match="trav_probes"):
        train(dict(cfg, out=str(tmp_path / "bad"), trav_probes=-1), progress=False)
