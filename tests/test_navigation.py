"""Algorithm 1 on hand-made maps with a stub policy: localisation, receding horizon, safety."""

from __future__ import annotations

import numpy as np
import pytest

from exaug.navigation.navigator import (
    Conditioning,
    Navigator,
    NavSettings,
    candidate_nodes,
    conditioning_warnings,
    localise,
    localise_confirmed,
    safety,
    training_conditioning,
)
from exaug.navigation.topomap import TopoMap, node_indices


class StubPolicy:
    """Goal images carry their node id in every pixel; the stub answers from a table:
    ends[id] = predicted end point (x, y, θ), cmd[id] = (v_1, ω_1), trav[id] = t_1."""

    def __init__(self, ends, cmd=None, trav=None):
        self.ends, self.cmd, self.trav = ends, cmd or {}, trav
        self.calls = []

    def prepare(self, image):
        return image

    def predict(self, image_c, goals, cond):
        ids = [int(g[0, 0, 0]) for g in goals]
        self.calls.append(ids)
        K = len(ids)
        vel = np.zeros((K, 4, 2))
        wp = np.zeros((K, 4, 3))
        for k, i in enumerate(ids):
            vel[k, 0] = self.cmd.get(i, (0.3, 0.1))
            wp[k, -1] = self.ends.get(i, (5.0, 0.0, 0.0))
        trav = None if self.trav is None else np.array([[self.trav.get(i, 0.9)] * 4 for i in ids])
        return {"vel": vel, "waypoints": wp, "trav": trav}


def _map(n_nodes: int) -> TopoMap:
    imgs = np.stack([np.full((4, 4, 3), i, np.uint8) for i in range(n_nodes)])
    return TopoMap(imgs, np.zeros((n_nodes, 3)), np.arange(n_nodes) * 2.0, {"radius": 0.2, "v_max": 0.5,
                                                                           "w_max": 1.0}, {})


COND = Conditioning(0.2, 0.2, 1.0, 0.5, 0.5)


def test_localisation_skips_to_the_farthest_node_within_the_thresholds():
    far = (2.0, 0.0, 0.0)
    # node 1 is close, node 3 is close, node 2 is not (a side step): the robot skips to 3
    assert localise(0, {1: (0.1, 0.0, 0.0), 2: far, 3: (0.3, 0.1, 0.1), 4: far, 5: far}, 5, 0.4, 0.2) == 3
    # distance alone is not enough: the angle must be within θ_l too (both signs)
    assert localise(0, {1: (0.1, 0.0, 0.25)}, 5, 0.4, 0.2) == 0
    assert localise(0, {1: (0.1, 0.0, -0.19)}, 5, 0.4, 0.2) == 1
    assert localise(0, {1: (0.39, 0.0, 0.0)}, 5, 0.4, 0.2) == 1
    assert localise(0, {1: (0.3, 0.3, 0.0)}, 5, 0.4, 0.2) == 0  # 0.42 m > d_l
    # only the next n_t nodes are considered
    assert localise(2, {n: (0.0, 0.0, 0.0) for n in range(3, 12)}, 5, 0.4, 0.2) == 7
    assert candidate_nodes(2, 20, 5) == [3, 4, 5, 6, 7, 8]
    assert candidate_nodes(17, 20, 5) == [18, 19, 20]


def test_navigator_advances_along_the_map_and_steers_to_the_next_subgoal():
    ends = {1: (0.2, 0.0, 0.0), 2: (1.0, 0.0, 0.0), 3: (0.3, 0.0, 0.1)}
    pol = StubPolicy(ends, cmd={4: (0.42, -0.3), 2: (0.2, 0.0)})
    nav = Navigator(pol, _map(8), COND, NavSettings(localisation="paper"))
    v, w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    # localised to 3 (1 and 3 within thresholds), so it drives towards 4 with (v_1, ω_1) of node 4
    assert info["n_c"] == 3 and info["subgoal"] == 4 and info["localised"]
    assert (v, w) == (0.42, -0.3)
    assert pol.calls[0] == [1, 2, 3, 4, 5, 6]  # one batch: the window and the node after it
    # nothing close: the node stays, the next subgoal stays 4
    pol.ends = {}
    _v, _w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["n_c"] == 3 and not info["localised"] and pol.calls[1] == [4, 5, 6, 7]
    # the goal node localised: done, and the robot stops
    pol.ends = {7: (0.1, 0.0, 0.0)}
    v, w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["done"] and nav.done and (v, w) == (0.0, 0.0)


def test_confirmed_localisation_advances_one_node_unless_a_farther_one_passes_twice_running():
    near, far = (0.1, 0.0, 0.0), (5.0, 0.0, 0.0)
    # node 1 passes: one node at once; node 3 passing alone is not enough on its first step
    n, st = localise_confirmed(0, {1: near, 2: far, 3: near, 4: far}, 5, 0.4, 0.2, {})
    assert n == 1 and st == {3: 1}
    # node 3 passes again on the next step: confirmed, the robot localises to it
    n, st = localise_confirmed(1, {2: far, 3: near, 4: far}, 5, 0.4, 0.2, st)
    assert n == 3 and st == {}
    # a far node that fires on one step and not the next is forgotten
    n, st = localise_confirmed(3, {4: far, 5: far, 6: near}, 5, 0.4, 0.2, {})
    n, st = localise_confirmed(n, {4: far, 5: far, 6: far}, 5, 0.4, 0.2, st)
    n, st = localise_confirmed(n, {4: far, 5: far, 6: near}, 5, 0.4, 0.2, st)
    assert n == 3 and st == {6: 1}
    # confirm_steps = 1 is the paper's rule
    ends = {1: near, 2: far, 3: near, 4: far, 5: far}
    assert localise_confirmed(0, ends, 5, 0.4, 0.2, {}, confirm_steps=1)[0] == localise(0, ends, 5, 0.4, 0.2) == 3


def test_the_navigator_keeps_the_confirmation_state_between_steps():
    near = (0.1, 0.0, 0.0)
    pol = StubPolicy({3: near})
    nav = Navigator(pol, _map(8), COND)  # the default: confirmed
    assert NavSettings().localisation == "confirmed"
    _v, _w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["n_c"] == 0 and info["subgoal"] == 1  # the paper's rule would be at 3 already
    _v, _w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["n_c"] == 3 and info["subgoal"] == 4 and "streak" not in info
    paper = Navigator(StubPolicy({3: near}), _map(8), COND, NavSettings(localisation="paper"))
    assert paper.step(np.zeros((4, 4, 3), np.uint8))[2]["n_c"] == 3
    with pytest.raises(ValueError, match="localisation"):
        NavSettings(localisation="farthest")


def test_next_localisation_tests_only_the_next_node():
    near = (0.1, 0.0, 0.0)
    pol = StubPolicy({1: near, 3: near})
    nav = Navigator(pol, _map(8), COND, NavSettings(localisation="next"))
    _v, _w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["n_c"] == 1 and pol.calls[0] == [1, 2]  # node 3 passing is never asked about
    _v, _w, info = nav.step(np.zeros((4, 4, 3), np.uint8))
    assert info["n_c"] == 1 and pol.calls[1] == [2, 3]


TRAINED = {"n_steps": 8, "radius": [0.0, 1.0], "w_limit": [0.5, 1.5],
           "stores": [{"dataset": "gs", "v_max": 0.5, "dt": 0.5, "reach": 2.0, "weight": 0.5},
                      {"dataset": "recon", "v_max": 1.0, "dt": 0.375, "reach": 3.0, "weight": 0.5}]}


def test_the_conditioning_comes_from_the_training_distribution_and_warns_outside_it():
    robot = {"radius": 0.35, "v_max": 0.4, "w_max": 0.8}
    c = training_conditioning(TRAINED, robot)
    # the robot keeps its v_max; dt puts the reach on the nearest store's (GS: 2.0 m)
    assert c.v_max == 0.4 and c.v_max * c.dt * 8 == pytest.approx(2.0) and c.w_limit == 0.8
    assert conditioning_warnings(c, TRAINED) == []
    raw = training_conditioning(TRAINED, robot, cond_mode="raw")
    assert (raw.v_max, raw.dt) == (0.5, 0.5) and conditioning_warnings(raw, TRAINED, "raw") == []
    # what the closed loop fed before: dt 0.5 s at 0.4 m/s is a reach of 1.6 m
    old = Conditioning.of_robot(robot, 0.5)
    msgs = conditioning_warnings(old, TRAINED)
    assert len(msgs) == 1 and "reach" in msgs[0] and "1.6 m" in msgs[0] and "[2, 3] m" in msgs[0]
    slow = Conditioning.of_robot(robot, c.dt, w_limit=0.3)
    assert any(m.startswith("ω_l (w_limit) = 0.3 rad/s") for m in conditioning_warnings(slow, TRAINED))
    assert conditioning_warnings(old, None) == []  # an old run folder records nothing to check


def test_safety_module_pivots_when_the_first_step_is_untraversable():
    assert safety(0.4, 0.5, 0.49, 0.5, 1.0, 0.25) == (0.0, 0.5, True)
    assert safety(0.4, 0.5, 0.5, 0.5, 1.0, 0.25) == (0.0, 0.5, True)  # Algorithm 1 passes only p^1 > 0.5
    assert safety(0.4, 0.5, 0.51, 0.5, 1.0, 0.25) == (0.4, 0.5, False)
    # a pivot needs a turn: at least pivot_min * ω_l, in ω_1's direction
    assert safety(0.4, -0.01, 0.1, 0.5, 1.2, 0.25) == (0.0, -0.3, True)
    assert safety(0.4, 0.5, None, 0.5, 1.0, 0.25) == (0.4, 0.5, False)  # no traversability head
    pol = StubPolicy({}, cmd={1: (0.4, 0.6)}, trav={1: 0.2})
    v, w, info = Navigator(pol, _map(4), COND).step(np.zeros((4, 4, 3), np.uint8))
    assert (v, w) == (0.0, 0.6) and info["pivot"] and info["t1"] == pytest.approx(0.2)


def test_map_nodes_every_two_seconds_and_the_artefact_round_trips(tmp_path):
    t = np.arange(0, 9.01, 0.25)
    idx = node_indices(t, 2.0)
    np.testing.assert_allclose(t[idx], [0, 2, 4, 6, 8, 9])
    m = TopoMap(np.random.default_rng(0).integers(0, 255, (len(idx), 6, 8, 3), dtype=np.uint8),
                np.c_[t[idx], t[idx] * 0, t[idx] * 0.1], t[idx], {"radius": 0.2}, {"model": "pinhole"},
                {"time": t, "pose": np.c_[t, t * 0, t * 0], "cmd": np.ones((len(t), 2))}, {"kind": "test"})
    back = TopoMap.load(m.save(tmp_path / "map"))
    np.testing.assert_array_equal(back.images, m.images)
    np.testing.assert_allclose(back.node_pose, m.node_pose)
    assert back.edges == [[i, i + 1] for i in range(len(idx) - 1)]
    assert back.path_length() == pytest.approx(9.0)


def test_a_damaged_map_folder_is_refused_naming_the_file_and_the_node(tmp_path):
    import json

    import cv2

    from exaug.pipeline.errors import InputError

    t = np.arange(3.0)
    m = TopoMap(np.zeros((3, 6, 8, 3), np.uint8), np.c_[t, t * 0, t * 0], t, {"radius": 0.2}, {"model": "pinhole"},
                {}, {})

    def damaged(name, edit):
        folder = m.save(tmp_path / name)
        doc = json.loads((folder / "map.json").read_text())
        edit(folder, doc)
        (folder / "map.json").write_text(json.dumps(doc))
        return folder

    cases = [
        (damaged("one", lambda f, d: d.update(nodes=d["nodes"][:1])), "at least two nodes"),
        (damaged("pose", lambda f, d: d["nodes"][1].update(pose=[0.0, 1.0])), "x, y, yaw"),
        (damaged("nan", lambda f, d: d["nodes"][2].update(time=float("nan"))), "finite"),
        (damaged("nokey", lambda f, d: d["nodes"][1].pop("time")), "index, pose"),
        (damaged("robot", lambda f, d: d.pop("robot")), "'robot'"),
        (damaged("gone", lambda f, d: (f / "images" / "node_001.png").unlink()), "node image"),
        (damaged("size", lambda f, d: cv2.imwrite(str(f / "images" / "node_002.png"), np.zeros((5, 5, 3), np.uint8))),
         "8x6 px"),
    ]
    for folder, text in cases:
        with pytest.raises(InputError, match=text) as e:
            TopoMap.load(folder)
        assert str(folder) in str(e.value)


def test_the_one_integrator_is_the_same_in_numpy_and_torch_and_from_a_start_pose():
    """The policy integrates its commands in torch, the simulator in numpy: the same poses."""
    import torch

    from exaug.pipeline.geometry import se2_compose
    from exaug.pipeline.planar import integrate_unicycle

    vel = np.random.default_rng(1).uniform(-1, 1, (3, 8, 2))
    np.testing.assert_array_equal(integrate_unicycle(vel, 0.5), integrate_unicycle(torch.tensor(vel), 0.5).numpy())
    start = np.array([1.0, -2.0, 0.7])
    np.testing.assert_allclose(integrate_unicycle(vel[0], 0.5, start=start),
                               se2_compose(start, integrate_unicycle(vel[0], 0.5)), atol=1e-12)
