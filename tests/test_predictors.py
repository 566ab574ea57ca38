"""The closed-loop predictors (evaluation/predictors.py) against policies whose answers are known.

The frames' images encode their index (red = frame, green = 255 on the off-path views), so a
stub policy can answer from the true poses: the *oracle* returns the true goal pose, *here*
always predicts that the goal is where the robot stands."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from exaug.evaluation.predictors import closed_loop_predictors, true_node
from exaug.pipeline.stores import ShardStore
from exaug.stages.closed_loop import spearman
from exaug.trainer.dataset import relabel_offpath
from exaug.trainer.evaluate import resolve_eval_config
from exaug.trainer.geometry import relative_pose
from exaug.trainer.synthetic import write_synthetic_shard

N_S = 4


def _index_images(pose):
    img = np.zeros((len(pose), 16, 16, 3), np.uint8)
    img[..., 0] = np.arange(len(pose))[:, None, None]
    return img


@pytest.fixture(scope="module")
def shard(tmp_path_factory):
    path = tmp_path_factory.mktemp("pred") / "gs.zarr"
    write_synthetic_shard(path, episodes=2, frames=40, size=(16, 16), rate=3.0, speed=0.5, pair_window=6,
                          image_fn=_index_images, offpath={"lateral": 0.3, "yaw": 0.3, "seed": 0}, with_truth=False)
    return path


class Stub(torch.nn.Module):
    """A policy that decodes the frames from the images and answers with ``answer(c, g, off)``:
    the goal pose [x, y, yaw] in I_c's robot frame (off: I_c is the off-path view)."""

    def __init__(self, answer, trav: float | None = None):
        super().__init__()
        self.answer, self.trav, self.n_steps, self.fct = answer, trav, N_S, None

    def forward(self, ic, ig, radius, w_limit, v_max, dt, radius_trav=None):
        rows = []
        for a, b in zip(ic, ig):
            off = int(a[1, 0, 0]) > 127
            c = 255 - int(a[0, 0, 0]) if off else int(a[0, 0, 0])
            rows.append(self.answer(c, int(b[0, 0, 0]), off))
        end = torch.tensor(np.asarray(rows), dtype=torch.float32)
        wp = end[:, None, :] * torch.linspace(1.0 / N_S, 1.0, N_S)[None, :, None]
        K = len(ic)
        trav = None if self.trav is None else torch.full((K, N_S), self.trav)
        return {"vel": torch.zeros(K, N_S, 2), "waypoints": wp, "trav": trav}


def _cfg(shard):
    return resolve_eval_config({"out": "unused", "shards": [str(shard)], "split": "all", "samples": 64,
                                "robot": {"radius": 0.2, "w_max": 1.0}})


def test_an_oracle_never_localises_ahead_and_a_policy_that_sees_every_goal_here_does(shard):
    st = ShardStore(shard)
    pose = np.asarray(st.data["pose"][:], np.float64)
    offs = np.asarray(st.data["offpath"][:], np.float64)

    def oracle(c, g, off):
        goal = relative_pose(pose[c], pose[g])
        return relabel_offpath(offs[c], goal, np.zeros((0, 3)))[0] if off else goal

    cfg = _cfg(shard)
    good = closed_loop_predictors(cfg, Stub(oracle), None, (16, 16), N_S)
    # nodes are 2 s = 1 m apart: two nodes ahead is never within d_l = 0.4 m; the own node always is
    assert good["false_loc"] == 0.0 and good["loc_hit"] == 1.0
    assert good["loc_ahead"] == 0.0 and good["loc_lead"] <= 0.0 and good["loc_steps"] > 10
    assert good["pga_offpath"] == 1.0 and good["offpath_n"] == cfg["samples"]
    here = closed_loop_predictors(cfg, Stub(lambda c, g, off: np.zeros(3)), None, (16, 16), N_S)
    assert here["false_loc"] == 1.0 and here["loc_hit"] == 1.0
    assert here["loc_ahead"] > 0.5 and here["loc_lead"] > 1.0
    assert here["pga_offpath"] < 0.5
    assert good["t1_contact"] is None and good["t1_free"] is None  # no traversability head


def test_a_policy_that_always_says_blocked_fires_in_contact_and_nowhere_free(shard):
    res = closed_loop_predictors(_cfg(shard), Stub(lambda c, g, off: np.zeros(3), trav=0.1), None, (16, 16), N_S)
    assert res["t1_free"] == 0.0 and res["t1_free_n"] > 0
    assert res["t1_contact"] in (None, 1.0)


def test_true_node_is_the_last_node_passed_or_a_later_one_within_d_l():
    pose = np.zeros((7, 3))
    pose[:, 0] = np.arange(7) * 0.5  # nodes at frames 0, 3, 6: x = 0, 1.5, 3 m
    nodes = np.array([0, 3, 6])
    assert [true_node(pose, nodes, f, 0.6) for f in range(7)] == [0, 0, 1, 1, 1, 2, 2]
    assert [true_node(pose, nodes, f, 0.4) for f in range(7)] == [0, 0, 0, 1, 1, 1, 2]


def test_spearman_orders_like_the_closed_loop():
    assert spearman([0.1, 0.2, 0.3], [0.0, 0.5, 1.0]) == pytest.approx(1.0)
    assert spearman([0.3, 0.2, 0.1], [0.0, 0.5, 1.0]) == pytest.approx(-1.0)
    assert spearman([1, 2], [1, 2]) is None and spearman([1, 1, 1], [0, 1, 2]) is None
