"""The closed-loop simulator: exact collisions, the same images as the synth renderer, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exaug.pipeline.manifests import shipped_manifest
from exaug.sim.collision import TriangleIndex, horizontal_clearance, horizontal_clearance_reference
from exaug.sim.obstacles import SimWorld
from exaug.sim.robot import SimRobot
from exaug.sim.simulator import Simulator
from exaug.synth.generators import build_world, world_params
from exaug.synth.mesh import MeshBuilder
from exaug.synth.textures import MATERIALS as M
from exaug.synth.world import World

PINHOLE = {"model": "pinhole", "width": 32, "height": 24, "fx": 20.0, "fy": 20.0, "cx": 15.5, "cy": 11.5,
           "mount": {"xyz": [0.1, 0.0, 0.4], "rpy": [0.0, 0.0, 0.0]}}


def _wall_world(wall_x: float = 3.0, kerb: bool = False) -> World:
    mb = MeshBuilder()
    mb.quad([(-5, -5, 0), (10, -5, 0), (10, 5, 0), (-5, 5, 0)], M["floor_tiles"])
    mb.aabox((wall_x, -3.0, 0.0), (wall_x + 0.2, 3.0, 2.0), M["wall_plaster"])
    if kerb:  # 3 cm high: below the body band's 5 cm
        mb.aabox((1.0, -3.0, 0.0), (1.2, 3.0, 0.03), M["kerb"])
    V, F, mats = mb.arrays()
    return World("gs", 0, 0, {}, V, F, mats, indoor=True)


def _robot(radius=0.3, v_max=0.5, w_max=1.0) -> SimRobot:
    return SimRobot.from_manifests({"name": "test", "radius": radius, "v_max": v_max, "w_max": w_max}, PINHOLE)


def test_robot_driven_at_a_wall_stops_at_the_contact_distance():
    sim = Simulator(SimWorld(_wall_world(3.0, kerb=True)), _robot(radius=0.3), dt=0.25)
    sim.reset((0.0, 0.0, 0.0))
    events = []
    for _ in range(40):
        res = sim.step(0.5, 0.0)
        events.append(res.event)
    # the face of the wall at x = 3.0 meets the 0.3 m body when the centre is at 2.7 m (bisection to 1 mm)
    assert sim.x == pytest.approx(2.7, abs=2e-3)
    assert sim.x <= 2.7 + 1e-6
    assert sum(events) == 1 and sim.collisions == 1  # one contact, however long the robot pushes
    # the kerb under the body band (3 cm < 5 cm) was driven over without a collision: the first
    # event is at the wall, after 2.7 / (0.5 * 0.25) steps
    assert events.index(True) == math.ceil(2.7 / 0.125) - 1
    # turning in place at the wall is free; backing off ends the contact
    assert not sim.step(0.0, 1.0).blocked
    sim.yaw = math.pi
    sim.step(0.5, 0.0)
    assert not sim.in_contact


def test_fast_clearance_agrees_with_the_literal_reference():
    world, route = build_world("gs", 1000, 0, world_params("gs", 60))
    sw = SimWorld(world, [{"shape": "box", "xy": [1.5, 0.1], "size": [0.4, 0.3, 0.6], "yaw": 0.4,
                           "material": "metal"},
                          {"shape": "cylinder", "xy": [2.5, -0.2], "radius": 0.15, "height": 0.8,
                           "material": "concrete"}])
    tris = sw.obstacle_triangles()
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(25):
        j = int(rng.integers(0, len(route.xy)))
        x, y = route.xy[j] + rng.normal(0.0, 0.6, 2)
        z0, z1 = sorted(rng.uniform(0.0, 1.2, 2))
        fast = sw.clearance(x, y, z0, z1, reach=1.0)
        ref = horizontal_clearance_reference(tris, x, y, z0, z1)
        if ref < 1.0:
            assert fast == pytest.approx(ref, abs=1e-5)
            checked += 1
        else:
            assert math.isinf(fast)
    assert checked >= 10
    # a slab holding the box's top (z = 0.6 m): under its footprint the clearance is 0; a slab
    # through its sides only: the distance to the nearest side (half its 0.3 m depth)
    box = TriangleIndex(sw.novel_index.tris[:12])
    assert horizontal_clearance(box, 1.5, 0.1, 0.5, 0.7, 1.0) == 0.0
    assert horizontal_clearance_reference(sw.novel_index.tris[:12], 1.5, 0.1, 0.5, 0.7) == 0.0
    assert horizontal_clearance(box, 1.5, 0.1, 0.3, 0.4, 1.0) == pytest.approx(0.15, abs=1e-6)


def test_simulator_image_equals_the_synth_renderer():
    world, route = build_world("gs", 1000, 1, world_params("gs", 60))
    robot = SimRobot.from_manifests(shipped_manifest("robots", "vizbot.yaml"),
                                    shipped_manifest("cameras", "vizbot_cam.yaml"))
    sim = Simulator(SimWorld(world), robot, image_size=(64, 64))
    x, y = route.xy[40]
    pose = (float(x), float(y), float(route.heading[40]) + 0.2)
    expected, _z = world.render(robot.camera_object((64, 64)), list(pose))
    np.testing.assert_array_equal(sim.observe(pose), expected)


def test_terrain_tilts_the_base_and_the_simulator_is_deterministic():
    world, route = build_world("recon", 1000, 0, world_params("recon", 40))
    sw = SimWorld(world)
    T = sw.base_matrix(5.0, 1.0, 0.3, 0.25)
    assert T[2, 3] == pytest.approx(float(world.ground_z(np.array([5.0, 1.0]))))
    assert abs(T[2, 2]) < 1.0  # the ground there is not level: the base is tilted
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)

    def drive():
        sim = Simulator(sw, _robot(0.25, 1.0, 1.5), dt=0.25)
        sim.reset((0.0, 0.0, 0.0))
        return [sim.step(0.8, 0.3 * math.sin(0.2 * k)).pose for k in range(30)]

    assert drive() == drive()


# ----------------------------------------------------------------------------- maps, trials, metrics


def _replay_setup():
    from exaug.evaluation.trials import EnvSpec, Settings, build_env, record_map

    robot = SimRobot.from_manifests(shipped_manifest("robots", "vizbot.yaml"), PINHOLE)
    st = Settings(kinds=("gs",), envs_per_kind=2, route_m={"gs": 5.0, "recon": 10.0}, video_every=0)
    env = EnvSpec("gs", 1, 1000, 42, 0.35, True)
    topomap = record_map(env, robot, st)
    sw, _route, _params = build_env(env)
    return robot, st, env, topomap, sw


def test_replay_self_check_reaches_the_goal_and_collides_with_a_placed_obstacle():
    from exaug.evaluation.trials import ReplayController, run_trial, trial_spec

    robot, st, env, topomap, sw = _replay_setup()
    assert topomap.source["recording_collisions"] == 0
    np.testing.assert_allclose(np.diff(topomap.node_time[:-1]), 2.0)  # a node every 2 s
    start = [float(v) for v in topomap.node_pose[0]]
    free = run_trial(Simulator(sw, robot, dt=st.dt), ReplayController(topomap), topomap,
                     {"start": start, "obstacles": []}, st)["metrics"]
    assert free["GA"] and free["CF"] and free["TC"] == 1.0
    on_path = {"shape": "cylinder", "xy": [float(v) for v in topomap.node_pose[3, :2]], "radius": 0.2,
               "height": 0.8, "material": "metal"}
    hit = run_trial(Simulator(sw.with_obstacles([on_path]), robot, dt=st.dt), ReplayController(topomap),
                    topomap, {"start": start, "obstacles": [on_path]}, st)["metrics"]
    assert not hit["CF"] and hit["collisions"] == 1 and not hit["GA"]
    # trials are a pure function of (seed, env, trial); obstacle environments get obstacles near subgoals
    a, b = trial_spec(env, 2, topomap, st, sw, robot), trial_spec(env, 2, topomap, st, sw, robot)
    assert a == b and a != trial_spec(env, 1, topomap, st, sw, robot)
    assert 1 <= len(a["obstacles"]) <= 2
    for ob in a["obstacles"]:
        assert np.linalg.norm(topomap.node_pose[:, :2] - ob["xy"], axis=1).min() < 0.8


def test_metrics_on_hand_made_trajectories():
    from exaug.evaluation.metrics import summarise, trial_metrics

    nodes = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    straight = np.c_[np.linspace(0, 2.8, 15), np.zeros(15)]
    m = trial_metrics(straight, np.linspace(0, 14, 15), 0, nodes, 0.5, 3.0, "goal")
    assert m["GA"] and m["CF"] and m["TC"] == 1.0 and m["SPL"] == pytest.approx(1.0)
    assert m["path_length_m"] == pytest.approx(2.8) and m["time_s"] == 14.0
    # a detour twice the reference length: SPL halves; passing node 2 at 0.6 m does not count
    detour = np.array([[0, 0], [1, 0], [1, 0.6], [2, 0.6], [3, 0.6], [3, 0.1], [3, 0.0]], float)
    detour_len = 1 + 0.6 + 1 + 1 + 0.6
    m = trial_metrics(detour, np.arange(7.0), 2, nodes, 0.5, 3.0, "goal")
    assert m["GA"] and not m["CF"] and m["collisions"] == 2
    assert m["TC"] == pytest.approx(2 / 3) and m["SPL"] == pytest.approx(3.0 / detour_len)
    # stopped short of the goal: no arrival, SPL 0, TC counts what was passed (a fast pass between samples too)
    short = np.array([[0, 0], [2.2, 0.0]])
    m = trial_metrics(short, np.array([0.0, 5.0]), 0, nodes, 0.5, 3.0, "stuck")
    assert not m["GA"] and m["SPL"] == 0.0 and m["TC"] == pytest.approx(2 / 3) and m["end"] == "stuck"
    s = summarise([{"GA": True, "CF": True, "TC": 1.0, "SPL": 1.0, "time_s": 10, "path_length_m": 3,
                    "collisions": 0}, {"GA": False, "CF": False, "TC": 0.5, "SPL": 0.0, "time_s": 20,
                                       "path_length_m": 1, "collisions": 3}])
    assert s["GA"] == 0.5 and s["TC"] == 0.75 and s["collisions"] == 3 and s["trials"] == 2


def test_traversability_tracking_counts_blocked_near_contact_and_free_elsewhere():
    from exaug.evaluation.metrics import trav_rates, trav_tracking

    # radius 0.35: clearance 0.35 is touching, 0.44 within 0.1 m, 0.5 and None (out of reach) free
    t1 = [0.9, 0.2, 0.9, 0.4, None, 0.1, 0.8]
    clearance = [None, 0.35, 0.35, 0.44, 0.35, 0.5, 0.5]
    c = trav_tracking(t1, clearance, radius=0.35, threshold=0.5)
    assert c == {"near_steps": 3, "near_fired": 2, "free_steps": 3, "free_clear": 2}  # the None t_1 is not counted
    r = trav_rates([c, trav_tracking([0.3], [0.36], 0.35)])
    assert r["t1_fires_near"] == pytest.approx(3 / 4) and r["t1_clear_free"] == pytest.approx(2 / 3)
    assert trav_rates([trav_tracking([None, None], [0.35, None], 0.35)])["t1_fires_near"] is None  # no head
