"""Closed-loop experiments with several training seeds (experiments.seeds): one trial set per
seed, and tables that pool every seed's trials with 95 % intervals and significance lines."""

import json
import re

import pytest
from test_closed_loop import CLOSED_LOOPS, write_run

from exaug.app import build_plan
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.runner import Input
from exaug.stages.closed_loop import ClosedLoopTablesStage


def plan_with_seeds(tmp_path, n: int | None):
    run = write_run(tmp_path, CLOSED_LOOPS)
    if n is not None:
        run.write_text(run.read_text().replace("experiments:\n", f"experiments:\n  seeds: {n}\n"))
    return build_plan(load_run_manifest(run))


def test_two_seeds_give_each_trained_method_a_trial_set_per_seed_and_baselines_one(tmp_path):
    plan = plan_with_seeds(tmp_path, 2)
    out = tmp_path / "out" / "closed_loop"
    nav = {st.out: st for st in plan.stages if st.name == "navigate"}
    sph, rs = out / "table_b" / "vizbot_spherical", out / "table_b" / "vizbot_realsense"
    assert set(nav) == {sph / m for m in ("exaug", "exaug.s1", "imitation", "imitation.s1", "random")} | \
        {rs / m for m in ("exaug", "exaug.s1", "random")} | \
        {out / "fig5" / "vizbot_spherical" / m for m in ("small", "small.s1", "large", "large.s1")}
    trains = {st.out.name: st for st in plan.stages if st.name == "train"}
    # seed k's trial set drives seed k's policy
    assert nav[sph / "exaug"].inputs["policy"].producer is trains["full-theta_s_spherical"]
    assert nav[sph / "exaug.s1"].inputs["policy"].producer is trains["full-theta_s_spherical.s1"]
    assert nav[sph / "imitation.s1"].inputs["policy"].producer is trains["imitation.s1"]
    # every seed of a Fig. 5 method drives under that method's conditions
    fig5 = out / "fig5" / "vizbot_spherical"
    assert nav[fig5 / "large.s1"].config["conditioning"] == nav[fig5 / "large"].config["conditioning"] == \
        {"radius": 1.0, "w_limit": 0.3}
    # the tables keep one method per manifest name, listing its seeds' folders; they read all of them
    (tables,) = [st for st in plan.stages if st.name == "closed-loop-tables"]
    methods = {m["name"]: m for m in tables.config["experiments"]["table_b"]["pairs"][0]["methods"]}
    assert set(methods) == {"exaug", "imitation", "random"}
    assert methods["exaug"]["seeds"] == ["exaug", "exaug.s1"] and methods["random"]["seeds"] == ["random"]
    assert {i.path for k, i in tables.inputs.items() if not k.startswith("maps:")} == set(nav)
    assert "table_b/vizbot_spherical/exaug.s1" in tables.inputs


def test_one_seed_keeps_the_folders_and_method_names(tmp_path):
    plan = plan_with_seeds(tmp_path, None)
    assert not [st for st in plan.stages if ".s1" in st.out.name]
    (tables,) = [st for st in plan.stages if st.name == "closed-loop-tables"]
    for e in tables.config["experiments"].values():
        for p in e["pairs"]:
            assert all(m["seeds"] == [m["name"]] for m in p["methods"])
    assert sorted(k for k in tables.inputs if k.startswith("table_b/vizbot_spherical/")) == \
        ["table_b/vizbot_spherical/exaug", "table_b/vizbot_spherical/imitation", "table_b/vizbot_spherical/random"]


def write_trials(d, ga: dict[str, list[int]]):
    """A NavigateStage output: summary.json's per-trial rows, GA (and CF) per world kind as given."""
    d.mkdir(parents=True)
    trials = {}
    for kind, vals in ga.items():
        for t, g in enumerate(vals):
            trials[f"{kind}-00-t{t}"] = {"GA": g, "CF": g, "TC": 0.5 + 0.5 * g, "SPL": 0.8 * g, "collisions": 0,
                                         "time_s": 10.0, "path_length_m": 4.0, "kind": kind, "novel": True}
    (d / "summary.json").write_text(json.dumps({"trials": trials, "summary": {}}))
    return Input(d)


def test_the_tables_pool_every_seed_with_an_interval_and_say_which_differences_are_significant(tmp_path):
    # ExAug: seed 0 reaches every indoor goal, seed 1 half of them; outdoors it never does.
    # Random (one trial set) reaches one indoor goal.  Indoors ExAug pools to 6/8 = 0.75.
    data = {"exaug": {"gs": [1, 1, 1, 1], "recon": [0, 0]}, "exaug.s1": {"gs": [1, 0, 1, 0], "recon": [0, 0]},
            "random": {"gs": [0, 0, 1, 0], "recon": [0, 0]}}
    inputs = {}
    for f, ga in data.items():
        inp = write_trials(tmp_path / f, ga)
        inputs[f"b/sph/{f}"] = inputs[f"r/loco/{f}"] = inp
    methods = [{"name": "exaug", "kind": "policy", "variant": "full", "camera": "theta_s_spherical",
                "train_mount_z": 0.3, "condition": {}, "seeds": ["exaug", "exaug.s1"]},
               {"name": "random", "kind": "baseline", "seeds": ["random"]}]
    robot = {"name": "locobot", "radius": 0.2, "v_max": 0.5, "w_max": 1.0}
    cfg = {"experiments": {
        "b": {"table": "cameras", "settings": {"kinds": ["gs", "recon"]},
              "pairs": [{"name": "sph", "label": "spherical", "camera_mount_z": 0.55, "robot": {}, "methods": methods}]},
        "r": {"table": "robots", "settings": {"kinds": ["gs", "recon"]},
              "pairs": [{"name": "loco", "label": "LoCoBot-like", "camera_mount_z": 0.6, "robot": robot,
                         "methods": methods}]}}}
    work = tmp_path / "work"
    work.mkdir()
    ClosedLoopTablesStage(tmp_path / "tables", inputs=inputs, config=cfg).process("tables", work)
    doc = json.loads((work / "tables.json").read_text())
    rows = {(r["env"], r["method"]): r for r in doc["b"]}
    ex = rows[("Indoor", "exaug")]
    assert ex["seeds"] == 2 and ex["trials"] == 8
    assert ex["GA"] == pytest.approx(0.75) and [s["GA"] for s in ex["per_seed"]] == [1.0, 0.5]
    assert ex["ci"]["GA"]["lo"] < 0.75 < ex["ci"]["GA"]["hi"]
    assert set(ex["ci"]) == {"GA", "CF", "TC"}
    assert rows[("Outdoor", "exaug")]["GA"] == 0.0  # the per-kind rows take only that kind's trials
    assert rows[("Indoor", "random")]["seeds"] == 1 and rows[("Indoor", "random")]["GA"] == 0.25
    # the new-robots table pools every world kind: 6 of 12 trials
    assert {r["method"]: r["GA"] for r in doc["r"]}["exaug"] == pytest.approx(0.5)
    md = (work / "tables.md").read_text()
    (line,) = [ln for ln in md.splitlines() if ln.startswith("| Indoor | ExAug (full)")]
    cells = [c.strip() for c in line.split("|")]
    assert cells[4:6] == ["2", "8"]  # seeds, trials
    assert cells[7] == f"0.75 [{ex['ci']['GA']['lo']:.2f}, {ex['ci']['GA']['hi']:.2f}]"
    # ExAug (full) minus Random, paired by trial (Random tiled over ExAug's seeds): GA 0.5 indoors
    sig = {(d.get("env"), d["method"]): d for d in doc["significance"]["b"]}
    d = sig[("Indoor", "random")]
    assert d["reference"] == "exaug" and d["GA"]["mean"] == pytest.approx(0.5) and d["GA"]["seeds"] == 2
    assert d["GA"]["lo"] <= 0.5 <= d["GA"]["hi"] and set(d) >= {"GA", "CF"}
    assert sig[("Outdoor", "random")]["GA"]["mean"] == 0.0 and not sig[("Outdoor", "random")]["GA"]["significant"]
    assert re.search(r"Indoor, spherical: ExAug \(full\) \[theta_s_spherical\] − Random: GA \+0\.50 "
                     r"\[-?\d\.\d\d, \d\.\d\d\] \((not )?significant\); CF \+0\.50", md)
    assert doc["significance"]["r"][0]["GA"]["mean"] == pytest.approx(6 / 12 - 1 / 6)
