"""The obstacle-density knob of the synth generators: clutter beside the recorded route that grows
with the density, never on the route, and no change at all to a world without it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from exaug.stages.synth import SynthStage
from exaug.synth.generators import build_world, generate, path_obstacle_proximity, world_params

VIZBOT = {"radius": 0.35, "v_max": 0.4, "w_max": 0.8}


def test_default_density_leaves_the_world_and_the_synth_fingerprint_unchanged(tmp_path):
    base = world_params("gs", 30, VIZBOT)
    assert world_params("gs", 30, VIZBOT, clutter=0.0) == base and "clutter" not in base
    w0, _ = build_world("gs", 3, 1, base)
    w1, _ = build_world("gs", 3, 1, world_params("gs", 30, VIZBOT, clutter=0.0))
    assert np.array_equal(w0.vertices, w1.vertices) and np.array_equal(w0.triangles, w1.triangles)
    # a dataset manifest's default (clutter: 0.0) is the stage a manifest without the key makes
    cfg = {"dataset": "gs", "seed": 0, "episodes": 1, "frames": 2}
    a = SynthStage(tmp_path / "a", config=dict(cfg))
    b = SynthStage(tmp_path / "a", config=dict(cfg, clutter=0.0))
    assert a.fingerprint() == b.fingerprint() and "clutter" not in b.config
    assert SynthStage(tmp_path / "a", config=dict(cfg, clutter=2.0)).fingerprint() != a.fingerprint()


@pytest.mark.parametrize("kind", ["gs", "recon"])
def test_more_density_puts_more_obstacles_near_the_path_and_the_drive_stays_clear(kind):
    counts, near = [], []
    for density in (0.0, 4.0, 12.0):
        P = world_params(kind, 36, VIZBOT, clutter=density)
        world, dr = generate(kind, 7, 0, P)
        counts.append(int(world.info.get("clutter", 0)))
        prox = path_obstacle_proximity(world, dr.pose, [0.6, 0.8], window=8)
        near.append(prox["frames"])
        # the recording never touches its own robot's cylinder (generate checks it)
        assert prox["min_clearance_m"] >= VIZBOT["radius"]
    assert counts[0] == 0 and counts[0] < counts[1] <= counts[2], counts
    for r in range(2):
        assert near[0][r] <= near[1][r] <= near[2][r], near
    assert near[2][1] > near[0][1], near


def test_path_obstacle_proximity_counts_frames_and_goal_paths():
    world, dr = generate("gs", 7, 0, world_params("gs", 36, VIZBOT, clutter=12.0))
    clear = world.clearance(dr.pose[:, :2], heights=(0.1, 0.3, 0.5))
    r = float(np.median(clear))
    p = path_obstacle_proximity(world, dr.pose, r, window=5)
    near = clear < r
    assert p["frames"] == [pytest.approx(near.mean())]
    want = np.mean([near[k + 1:k + 6].any() for k in range(len(near) - 5)])
    assert p["paths"] == [pytest.approx(want)] and p["n_paths"] == len(near) - 5
    # a clutter world is a pure function of its params, as load_world rebuilds it from world.json
    P = json.loads(json.dumps(world_params("gs", 36, VIZBOT, clutter=12.0)))
    again, _ = build_world("gs", 7, 0, P)
    assert np.array_equal(again.vertices, world.vertices)


def test_closed_loop_worlds_take_the_generator_clutter_and_keep_their_settings_without_it():
    from types import SimpleNamespace

    from exaug.evaluation.trials import Settings, build_env, environments

    assert "world_clutter" not in Settings().to_json()  # fingerprints of runs without the knob
    robot = SimpleNamespace(radius=0.35)
    st = Settings(kinds=("gs",), envs_per_kind=1, route_m={"gs": 6.0}, world_clutter=8.0)
    assert Settings.from_json(st.to_json()) == st
    (env,) = environments(st, robot)
    _sw, _route, params = build_env(env)
    (plain,) = environments(Settings(kinds=("gs",), envs_per_kind=1, route_m={"gs": 6.0}), robot)
    assert params["clutter"] == 8.0 and "clutter" not in build_env(plain)[2]
    world, _ = build_world("gs", env.world_seed, env.index, params)
    assert world.info["clutter"] > 0
