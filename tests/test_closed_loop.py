"""Named closed-loop experiments (experiments.closed_loops): the Fig. 5 gap world, the new robot
manifests, the run-manifest wiring (without running it) and the tables stage."""

import json
from pathlib import Path

import numpy as np
import pytest
from run_fixtures import write_recon_dataset

from exaug.app import build_plan
from exaug.evaluation.trials import EnvSpec, Settings, body_clearance, build_env, environments
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.manifests import ManifestError, load_camera, load_robot
from exaug.sim import gapworld
from exaug.sim.robot import SimRobot

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = REPO / "manifests"


# ----------------------------------------------------------------------------- the Fig. 5 world


def test_the_gap_world_is_the_same_for_every_seed_and_has_a_gap_only_a_small_robot_fits():
    a, _ra, _pa = build_env(EnvSpec("gap", 0, 1000, 75, 0.35, False))
    b, _rb, _pb = build_env(EnvSpec("gap", 1, 1007, 75, 0.18, False))
    assert np.array_equal(a.base.vertices, b.base.vertices) and np.array_equal(a.base.triangles, b.base.triangles)
    assert np.array_equal(a.base.tri_material, b.base.tri_material)
    mid = gapworld.BARRIER_X + gapworld.BARRIER_T / 2
    # the gap, measured against the mesh in the body band: a robot of r_s = 0.2 fits, one of 1.0 does not
    half_gap = a.clearance(mid, 0.0, 0.2, 0.65, 3.0)
    assert 2 * 0.2 < 2 * half_gap < 2 * 1.0
    # the way round (beyond the partition's free end) is wide enough for r_s = 1.0
    y_round = (gapworld.PART_Y1 + gapworld.ROOM_Y1) / 2
    assert a.clearance(mid, y_round, 0.2, 0.65, 3.0) > 1.0


def test_passage_names_which_way_a_path_passed_the_partition():
    x = np.linspace(0.0, 8.0, 50)
    straight = np.stack([x, np.zeros_like(x)], 1)
    detour = np.stack([x, 3.0 * np.sin(np.pi * x / 8.0)], 1)
    short = straight[:10]
    assert gapworld.passage(straight)["way"] == "gap"
    assert gapworld.passage(detour)["way"] == "round" and gapworld.passage(detour)["y_m"] > gapworld.PART_Y1
    assert gapworld.passage(short)["way"] == "none"


def test_the_map_of_the_gap_world_drives_through_the_gap_without_collision():
    from exaug.evaluation.trials import record_map

    robot = SimRobot.from_manifests(MANIFESTS / "robots" / "vizbot.yaml", MANIFESTS / "cameras" / "vizbot_cam.yaml")
    st = Settings(kinds=("gap",), envs_per_kind=1, trials=1, video_every=0)
    (env,) = environments(st, robot)
    m = record_map(env, robot, st, image_size=(32, 32))
    assert m.source["recording_collisions"] == 0
    assert gapworld.passage(m.record["pose"][:, :2] if isinstance(m.record["pose"], np.ndarray)
                            else np.asarray(m.record["pose"])[:, :2])["way"] == "gap"
    sw, _r, _p = build_env(env)
    # the recording's closest approach leaves the Vizbot's body clear (the gap is wider than 2 x 0.35 m)
    assert min(body_clearance(sw, x, y, robot) for x, y, _ in m.node_pose) > robot.radius


# ----------------------------------------------------------------------------- new robots


@pytest.mark.parametrize("robot, camera", [("locobot", "locobot_realsense"), ("vizbot_double", "vizbot_double_spherical")])
def test_the_new_robot_manifests_validate_and_say_where_their_numbers_come_from(robot, camera):
    r = load_robot(MANIFESTS / "robots" / f"{robot}.yaml")
    c = load_camera(MANIFESTS / "cameras" / f"{camera}.yaml")
    assert r["description"] and c["description"]
    sim = SimRobot.from_manifests(MANIFESTS / "robots" / f"{robot}.yaml", MANIFESTS / "cameras" / f"{camera}.yaml")
    assert sim.camera_object().width > 0
    vizbot = load_robot(MANIFESTS / "robots" / "vizbot.yaml")
    if robot == "locobot":  # a Kobuki base, a higher camera, a smaller ω range than the training robots
        assert r["radius"] == pytest.approx(0.18, abs=0.01) and r["w_max"] < 1.5
        assert c["mount"]["xyz"][2] > load_camera(MANIFESTS / "cameras" / "vizbot_spherical.yaml")["mount"]["xyz"][2]
    else:
        assert r["radius"] == pytest.approx(2 * vizbot["radius"])


def test_the_two_height_cameras_differ_only_in_mount_z():
    lo = load_camera(MANIFESTS / "cameras" / "vizbot_theta_low.yaml")
    hi = load_camera(MANIFESTS / "cameras" / "vizbot_theta_high.yaml")
    assert (lo["mount"]["xyz"][2], hi["mount"]["xyz"][2]) == (0.3, 0.6)
    strip = ({k: v for k, v in d.items() if k not in ("mount", "name", "description")} for d in (lo, hi))
    assert next(strip) == next(strip)
    assert lo["mount"]["xyz"][:2] == hi["mount"]["xyz"][:2] and lo["mount"]["rpy"] == hi["mount"]["rpy"]


# ----------------------------------------------------------------------------- the run-manifest wiring


def write_run(root: Path, closed_loops: str) -> Path:
    write_recon_dataset(root / "m")
    run = root / "m" / "run.yaml"
    run.write_text(f"""\
out: ../out
datasets: [recon.yaml]
target_cameras: [{MANIFESTS}/cameras/realsense_d435i.yaml, {MANIFESTS}/cameras/theta_s_spherical.yaml]
params:
  train: {{steps: 7}}
experiments:
  robot: {MANIFESTS}/robots/vizbot.yaml
  closed_loops:
{closed_loops}
""")
    return run


CLOSED_LOOPS = f"""\
    table_b:
      table: cameras
      robot: {MANIFESTS}/robots/vizbot.yaml
      baselines: [random]
      settings: {{kinds: [gs, recon], envs_per_kind: 1, trials: 1}}
      pairs:
        - {{label: spherical, camera: {MANIFESTS}/cameras/vizbot_spherical.yaml,
           policies: {{exaug: full@theta_s_spherical, imitation: imitation}}}}
        - {{label: narrow FoV, camera: {MANIFESTS}/cameras/vizbot_realsense.yaml,
           policies: {{exaug: full@realsense_d435i}}}}
    fig5:
      table: conditioning
      robot: {MANIFESTS}/robots/vizbot.yaml
      pairs:
        - camera: {MANIFESTS}/cameras/vizbot_spherical.yaml
          policies: {{small: full@theta_s_spherical, large: full@theta_s_spherical}}
          conditions: {{small: {{radius: 0.2}}, large: {{radius: 1.0, w_limit: 0.3}}}}
"""


def test_closed_loops_build_one_map_stage_per_pair_and_one_trial_set_per_method_in_their_own_folders(tmp_path):
    plan = build_plan(load_run_manifest(write_run(tmp_path, CLOSED_LOOPS)))
    out = tmp_path / "out" / "closed_loop"
    maps = {st.out for st in plan.stages if st.name == "navigate-maps"}
    nav = {st.out: st for st in plan.stages if st.name == "navigate"}
    assert maps == {out / "table_b" / "vizbot_spherical" / "maps", out / "table_b" / "vizbot_realsense" / "maps",
                    out / "fig5" / "vizbot_spherical" / "maps"}
    assert set(nav) == {out / "table_b" / "vizbot_spherical" / m for m in ("exaug", "imitation", "random")} | \
        {out / "table_b" / "vizbot_realsense" / m for m in ("exaug", "random")} | \
        {out / "fig5" / "vizbot_spherical" / m for m in ("small", "large")}
    outs = [st.out for st in plan.stages]
    assert len(outs) == len(set(outs)), "two stages write one folder"
    # one TrainStage per policy, shared by every experiment that names it; ExAug on its camera's shards,
    # imitation on the source views
    trains = {st.out.name: st for st in plan.stages if st.name == "train"}
    assert set(trains) == {"full-theta_s_spherical", "full-realsense_d435i", "imitation"}
    assert all(k.startswith("shard:theta_s_spherical/") for k in trains["full-theta_s_spherical"].inputs)
    assert all(k.startswith("shard:source/") for k in trains["imitation"].inputs)
    ex = nav[out / "table_b" / "vizbot_spherical" / "exaug"]
    assert ex.inputs["policy"].producer is trains["full-theta_s_spherical"]
    assert ex.inputs["policy"].path == trains["full-theta_s_spherical"].out
    assert ex.config["robot"]["camera"]["name"] == "vizbot_spherical"
    assert ex.config["settings"]["kinds"] == ["gs", "recon"]
    # Fig. 5: the same policy under each pair's conditions, in the gap world
    small, large = nav[out / "fig5" / "vizbot_spherical" / "small"], nav[out / "fig5" / "vizbot_spherical" / "large"]
    assert small.inputs["policy"].producer is large.inputs["policy"].producer is trains["full-theta_s_spherical"]
    assert small.config["conditioning"]["radius"] == 0.2
    assert large.config["conditioning"] == {"radius": 1.0, "w_limit": 0.3}
    assert small.config["settings"]["kinds"] == ["gap"] and small.config["settings"]["envs_per_kind"] == 1
    # one tables stage after every trial set, reading them all; no offline evaluation without table_a
    (tables,) = [st for st in plan.stages if st.name == "closed-loop-tables"]
    assert tables.out == out / "tables"
    assert {i.path for k, i in tables.inputs.items() if not k.startswith("maps:")} == set(nav)
    assert plan.stages.index(tables) > max(plan.stages.index(s) for s in nav.values())
    assert not [st for st in plan.stages if st.name == "evaluate"]


def test_a_closed_loops_experiment_with_train_drives_policies_trained_for_it_and_others_keep_theirs(tmp_path):
    exp = CLOSED_LOOPS.replace("      baselines: [random]\n",
                               "      baselines: [random]\n      train: {steps: 11, datasets: [recon]}\n", 1)
    plan = build_plan(load_run_manifest(write_run(tmp_path, exp)))
    out = tmp_path / "out" / "closed_loop"
    nav = {st.out: st for st in plan.stages if st.name == "navigate"}
    trains = {st.out.name: st for st in plan.stages if st.name == "train"}
    own = nav[out / "table_b" / "vizbot_spherical" / "exaug"].inputs["policy"].producer
    assert own is trains["full-theta_s_spherical-closed-loop"] and own.config["train"]["steps"] == 11
    assert nav[out / "table_b" / "vizbot_spherical" / "imitation"].inputs["policy"].producer is \
        trains["imitation-closed-loop"]
    # fig5 has no train: it drives the run's own policy
    assert nav[out / "fig5" / "vizbot_spherical" / "small"].inputs["policy"].producer is \
        trains["full-theta_s_spherical"]
    bad = write_run(tmp_path / "bad", exp.replace("datasets: [recon]}", "datasets: [kitti]}"))
    with pytest.raises(ManifestError, match="closed_loops.train.datasets"):
        build_plan(load_run_manifest(bad))


def test_the_shipped_closed_loop_run_builds_every_experiment_without_output_collisions():
    plan = build_plan(load_run_manifest(MANIFESTS / "runs" / "closed_loop.yaml"))
    outs = [st.out for st in plan.stages]
    assert len(outs) == len(set(outs))
    (tables,) = [st for st in plan.stages if st.name == "closed-loop-tables"]
    assert set(tables.config["experiments"]) == {"table_b", "table_ii", "fig5", "new_robots"}
    assert {e["table"] for e in tables.config["experiments"].values()} == {"cameras", "heights", "conditioning",
                                                                           "robots"}
    # Table II: each height's ExAug trains on the shards of that height's camera
    trains = {st.out.name: st for st in plan.stages if st.name == "train"}
    assert {"full-vizbot_theta_low", "full-vizbot_theta_high"} <= set(trains)
    pairs = {p["name"]: p for p in tables.config["experiments"]["table_ii"]["pairs"]}
    # (DVMPC trains on GS's raw views: no training camera height)
    assert {m["name"]: m["train_mount_z"] for m in pairs["high"]["methods"]} == {"exaug": 0.6, "other_height": 0.3,
                                                                               "dvmpc": None}


@pytest.mark.parametrize("edit, key", [
    (("table_b:", "maps:"), "experiments.closed_loops.maps"),
    (("full@realsense_d435i", "full@elp_fisheye"), "experiments.closed_loops.table_b.pairs[1].policies.exaug"),
    (("{small: {radius: 0.2}", "{tiny: {radius: 0.2}"), "experiments.closed_loops.fig5.pairs[0].conditions.tiny"),
    (("table: cameras", "table: chairs"), "experiments.closed_loops.table_b.table"),
    (("imitation: imitation", "imitation: full"), "experiments.closed_loops.table_b.pairs[0].policies.imitation"),
])
def test_a_bad_closed_loop_experiment_is_a_manifest_error_naming_its_key(tmp_path, edit, key):
    with pytest.raises(ManifestError) as e:
        load_run_manifest(write_run(tmp_path, CLOSED_LOOPS.replace(*edit)))
    assert e.value.key == key


# ----------------------------------------------------------------------------- the tables stage


def test_the_tables_stage_puts_the_papers_figures_beside_the_matching_rows(tmp_path):
    from exaug.pipeline.runner import Input
    from exaug.stages.closed_loop import ClosedLoopTablesStage

    def nav_out(name, tc):
        d = tmp_path / name
        d.mkdir(parents=True)
        row = {"trials": 2, "GA": 0.5, "CF": 1.0, "TC": tc, "SPL": 0.4, "time_s": 10.0, "path_length_m": 4.0,
               "collisions": 0}
        # the per-trial rows the tables pool (a NavigateStage's summary.json "trials"), averaging to ``row``
        trials = {f"gs-00-t{t}": dict(row, GA=float(t), kind="gs", novel=True) for t in (0, 1)}
        for r in trials.values():
            del r["trials"]
        (d / "summary.json").write_text(json.dumps({"trials": trials, "summary": {"all": row, "gs": row}}))
        return Input(d)

    methods = [{"name": "exaug", "kind": "policy", "variant": "full", "camera": "theta_s_spherical",
                "train_mount_z": 0.3, "condition": {}},
               {"name": "random", "kind": "baseline"}]
    cfg = {"experiments": {"b": {"table": "cameras", "settings": {"kinds": ["gs"]},
                                 "pairs": [{"name": "sph", "label": "spherical", "camera_mount_z": 0.55,
                                            "robot": {}, "methods": methods}]}}}
    st = ClosedLoopTablesStage(tmp_path / "tables", inputs={"b/sph/exaug": nav_out("e", 0.75),
                                                            "b/sph/random": nav_out("r", 0.25)}, config=cfg)
    work = tmp_path / "work"
    work.mkdir()
    st.process("tables", work)
    md = (work / "tables.md").read_text()
    rows = {line.split("|")[2].strip(): line for line in md.splitlines() if line.startswith("| Indoor")}
    assert "0.75" in rows["ExAug (full) [theta_s_spherical]"] and "0.939" in rows["ExAug (full) [theta_s_spherical]"]
    assert "0.25" in rows["Random"] and "0.939" not in rows["Random"]
    assert "0.678" in rows["DVMPC (not run here)"]  # the paper's DVMPC row stays beside ours
    assert json.loads((work / "tables.json").read_text())["b"][0]["paper"] == [0.939, 0.889, 0.944]


def test_the_conditioning_table_says_which_way_each_condition_passed_and_draws_their_paths(tmp_path):
    from exaug.pipeline.runner import Input
    from exaug.stages.closed_loop import ClosedLoopTablesStage

    robot = SimRobot.from_manifests(MANIFESTS / "robots" / "vizbot.yaml", MANIFESTS / "cameras" / "vizbot_cam.yaml")
    x = np.linspace(0.0, 8.0, 40)
    paths = {"small": np.stack([x, np.zeros_like(x)], 1),  # through the gap
             "large": np.stack([x, 3.1 * np.sin(np.pi * x / 8.0)], 1)}  # round the partition's free end
    inputs = {"maps:f/p": Input(tmp_path / "maps")}
    (tmp_path / "maps").mkdir()
    for m, xy in paths.items():
        d = tmp_path / m / "trials" / "gap-00-t0"
        d.mkdir(parents=True)
        pose = np.concatenate([xy, np.zeros((len(xy), 1))], 1).tolist()
        metrics = {"GA": True, "CF": True, "path_length_m": 8.0, "time_s": 20.0}
        (d / "trial.json").write_text(json.dumps({"key": "gap-00-t0", "spec": {"obstacles": []}, "metrics": metrics,
                                                 "log": {"pose": pose, "cmd": [[0.4, 0.1]] * (len(xy) - 1)}}))
        inputs[f"f/p/{m}"] = Input(tmp_path / m)
    methods = [{"name": m, "kind": "policy", "variant": "full", "camera": "c", "train_mount_z": 0.3,
                "condition": {"radius": r}} for m, r in (("small", 0.2), ("large", 1.0))]
    cfg = {"experiments": {"f": {"table": "conditioning", "settings": {"kinds": ["gap"]},
                                 "pairs": [{"name": "p", "label": "p", "camera_mount_z": 0.45,
                                            "robot": robot.to_json(), "methods": methods}]}}}
    work = tmp_path / "work"
    work.mkdir()
    ClosedLoopTablesStage(tmp_path / "tables", inputs=inputs, config=cfg).process("tables", work)
    rows = {r["method"]: r for r in json.loads((work / "tables.json").read_text())["f"]}
    assert rows["small"]["way"] == "gap" and rows["large"]["way"] == "round"
    assert rows["small"]["r_s"] == 0.2 and rows["large"]["r_s"] == 1.0
    # the straight path passes the gap's edges 0.55 m from the Vizbot's centre: 0.2 m of body clearance
    assert rows["small"]["min_body_clearance_m"] == pytest.approx(gapworld.GAP_WIDTH / 2 - robot.radius, abs=0.02)
    assert (work / "paths_f_p.png").stat().st_size > 1000
