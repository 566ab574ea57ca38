"""The objective J term by term, each against a value worked out by hand.

Frames: everything in I_c's robot frame (x forward, y left, z up); r_s = 0.5 m and the
height band 0.2-0.65 m unless a test says otherwise.
"""

import math

import numpy as np
import pytest
import torch

from exaug.trainer.geometry import integrate_unicycle, relative_pose
from exaug.trainer.objective import j_diff, j_geo, j_imitation, j_pose, j_trav, objective, traversability_gt

T = torch.tensor
#: The body height band of these tests [m] (the pipeline's default; a shard records its own).
BAND = (0.2, 0.65)


def test_j_pose_includes_position_and_yaw():
    # last waypoint (1, 2, 0), goal (2, 0, pi/2): dx = 1, dy = -2, dyaw = pi/2
    # -> 1 + 4 + (2 - 2 cos(pi/2)) = 7.  Second sample exact: 0.  Mean = 3.5.
    wp = T([[[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]], [[0.0, 0.0, 0.0], [1.0, 1.0, 0.3]]])
    goal = T([[2.0, 0.0, math.pi / 2], [1.0, 1.0, 0.3]])
    assert j_pose(wp, goal, reduction="none").tolist() == pytest.approx([7.0, 0.0], abs=1e-6)
    assert j_pose(wp, goal).item() == pytest.approx(3.5, abs=1e-6)


def test_j_pose_yaw_has_no_jump_at_pi():
    # dyaw = pi - 0.01 and dyaw = -(pi - 0.01) are the same rotation: same cost, 2 - 2cos(pi - 0.01).
    wp = T([[[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]]])
    goal = T([[0.0, 0.0, math.pi - 0.01], [0.0, 0.0, -(math.pi - 0.01)]])
    v = j_pose(wp, goal, reduction="none")
    assert v[0].item() == pytest.approx(v[1].item()) == pytest.approx(2 - 2 * math.cos(math.pi - 0.01))


def _geo_example():
    # Sample 0: three waypoints, six points (the last is padding), r_s = 0.5.
    wp = T([[[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2], [5.0, 5.0, 0.0]]])
    pts = T([[[0.3, 0.0, 0.4],    # A, weight 2
              [0.0, 0.4, 0.3],    # B, weight 1
              [0.2, 0.0, 0.1],    # C, below the band (ground): never counts
              [0.6, 0.0, 0.4],    # D, weight 4
              [1.0, 0.2, 0.5],    # F, weight 3
              [0.1, 0.0, 0.4]]])  # E, padding (valid False)
    w = T([[2.0, 1.0, 5.0, 4.0, 3.0, 9.0]])
    valid = T([[True, True, True, True, True, False]])
    return wp, pts, w, valid, T([0.5])


def test_j_geo_matches_hand_value():
    # waypoint 1 (origin): A d=0.3 -> 2*(0.5-0.3)^2 = 0.08; B d=0.4 -> 1*0.1^2 = 0.01;
    #   D d=0.6 and F d=sqrt(1.04) are outside r_s; C is below 0.2 m; E is padding.
    # waypoint 2 (1, 0): F d=0.2 -> 3*0.3^2 = 0.27; D d=0.4 -> 4*0.1^2 = 0.04; A d=0.7, B d>1 outside.
    # waypoint 3 (5, 5): nothing.  L = 4 masked entries.  J_geo = (0.08+0.01+0.27+0.04)/4 = 0.1
    wp, pts, w, valid, r = _geo_example()
    assert j_geo(wp, pts, w, valid, r, BAND).item() == pytest.approx(0.1, abs=1e-6)


def test_each_sample_is_masked_by_its_own_band():
    # A batch mixes shards; each sample's cloud is judged in its shard's band.  Sample 2's band
    # (0.45, 0.65) leaves only F (z = 0.5) of the example: at waypoint 2, 3 * 0.3^2 = 0.27, L = 1.
    wp, pts, w, valid, r = _geo_example()
    wp2, pts2, w2, valid2 = (torch.cat([x, x]) for x in (wp, pts, w, valid))
    bands = T([[0.2, 0.65], [0.45, 0.65]])
    per = j_geo(wp2, pts2, w2, valid2, T([0.5, 0.5]), bands, reduction="none")
    assert per.tolist() == pytest.approx([0.1, 0.27], abs=1e-6)
    assert traversability_gt(wp2, pts2, valid2, T([0.5, 0.5]), bands).tolist() == [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]


def test_j_geo_is_zero_without_points_inside_and_averages_per_sample():
    wp, pts, w, valid, r = _geo_example()
    # Second sample: the same points but r_s = 0.05 m: nothing inside, L = 0 -> 0 (not NaN).
    wp2, pts2, w2, valid2 = (torch.cat([x, x]) for x in (wp, pts, w, valid))
    per = j_geo(wp2, pts2, w2, valid2, T([0.5, 0.05]), BAND, reduction="none")
    assert per.tolist() == pytest.approx([0.1, 0.0], abs=1e-6)
    assert j_geo(wp2, pts2, w2, valid2, T([0.5, 0.05]), BAND).item() == pytest.approx(0.05, abs=1e-6)


def test_j_geo_gradient_pushes_waypoint_away_from_obstacle():
    # One point 0.2 m ahead of a waypoint at the origin: moving the waypoint back (-x) reduces J_geo.
    wp = T([[[0.0, 0.0, 0.0]]], requires_grad=True)
    j = j_geo(wp, T([[[0.2, 0.0, 0.4]]]), T([[1.0]]), T([[True]]), T([0.5]), BAND)
    j.backward()
    assert wp.grad[0, 0, 0].item() > 0  # dJ/dx > 0: gradient descent moves the waypoint to -x


def test_traversability_target_from_the_same_cylinder():
    # Waypoints 1 and 2 have points inside (see above): 0; waypoint 3 is clear: 1.
    wp, pts, w, valid, r = _geo_example()
    assert traversability_gt(wp, pts, valid, r, BAND).tolist() == [[0.0, 0.0, 1.0]]


def test_j_diff_and_j_trav_and_imitation():
    # v: 0.1 -> 0.3 -> 0.3, w: 0 -> 0.5 -> -0.5: (0.2^2 + 0.5^2) + (0^2 + 1^2) = 1.29
    vel = T([[[0.1, 0.0], [0.3, 0.5], [0.3, -0.5]]])
    assert j_diff(vel).item() == pytest.approx(1.29, abs=1e-6)
    # t = (0.2, 0.9, 0.5), t_gt = (0, 1, 1): 0.04 + 0.01 + 0.25 = 0.30
    assert j_trav(T([[0.2, 0.9, 0.5]]), T([[0.0, 1.0, 1.0]])).item() == pytest.approx(0.30, abs=1e-6)
    # l2 to recorded (0.1, 0), (0.1, 0), (0.3, 0): 0 + (0.04 + 0.25) + 0.25 = 0.54
    target = T([[[0.1, 0.0], [0.1, 0.0], [0.3, 0.0]]])
    assert j_imitation(vel, target).item() == pytest.approx(0.54, abs=1e-6)


def test_objective_is_the_weighted_sum():
    # Waypoints and cloud of the J_geo example (J_geo = 0.1, t_gt = (0, 0, 1)); goal (5, 4, 0) is
    # 1 m from the last waypoint (5, 5, 0): J_pose = 1.  vel as above: J_diff = 1.29.
    # t = (0.2, 0.9, 0.5): J_trav = 0.04 + 0.81 + 0.25 = 1.10.
    # J = 1 + 5e3 * 0.1 + 0.025 * 1.29 + 0.25 * 1.10 = 501.30725
    wp, pts, w, valid, r = _geo_example()
    out = {"waypoints": wp, "vel": T([[[0.1, 0.0], [0.3, 0.5], [0.3, -0.5]]]), "trav": T([[0.2, 0.9, 0.5]])}
    batch = {"goal_pose": T([[5.0, 4.0, 0.0]]), "cloud_points": pts, "cloud_weights": w, "cloud_valid": valid,
             "radius": r, "band": T([BAND])}
    terms = objective(out, batch)
    assert terms["total"].item() == pytest.approx(501.30725, rel=1e-6)
    assert terms["j_dagger"].item() == pytest.approx(501.03225, rel=1e-6)
    # w_g = 0 is the "ExAug without J_geo" ablation: 1 + 0.03225 + 0.275
    assert objective(out, batch, w_g=0.0)["total"].item() == pytest.approx(1.30725, rel=1e-6)


def test_unicycle_integration_is_exact_on_arcs():
    # v = 1 m/s, w = pi rad/s for 0.5 s: a quarter circle of radius 1/pi -> (1/pi, 1/pi, pi/2).
    # Then 0.5 s straight at v = 1 along +y: (1/pi, 1/pi + 0.5, pi/2).
    wp = integrate_unicycle(T([[[1.0, math.pi], [1.0, 0.0]]], dtype=torch.float64), T([0.5], dtype=torch.float64))
    assert wp[0].tolist() == [pytest.approx([1 / math.pi, 1 / math.pi, math.pi / 2]),
                              pytest.approx([1 / math.pi, 1 / math.pi + 0.5, math.pi / 2])]


def test_relative_pose_in_the_current_robot_frame():
    # Current at (1, 1) facing +y; goal at (1, 3) facing -x: 2 m ahead, turned +pi/2.
    rel = relative_pose(np.array([1.0, 1.0, math.pi / 2]), np.array([1.0, 3.0, math.pi]))
    assert rel.tolist() == pytest.approx([2.0, 0.0, math.pi / 2])
