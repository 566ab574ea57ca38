"""The DAG of a run manifest routes every setting to the stage that uses it, or refuses it."""

from pathlib import Path

import pytest
from click.testing import CliRunner
from run_fixtures import write_recon_dataset

from exaug.app import build_plan
from exaug.cli import main
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.manifests import ManifestError

REPO = Path(__file__).resolve().parents[1]
MANIFESTS = REPO / "manifests"


def write_run(root: Path, params: str = "", experiments: str = "") -> Path:
    write_recon_dataset(root / "m")
    run = root / "m" / "run.yaml"
    run.write_text(f"""\
out: ../out
datasets: [recon.yaml]
target_cameras: [{MANIFESTS}/cameras/realsense_d435i.yaml]
params:
{params or "  ingest: {min_episode_frames: 4}"}
{experiments}
""")
    return run


#: Table I[a] on the held-out Vizbot (the recon dataset trains imitation learning).
TABLE_A = f"""\
experiments:
  robot: {MANIFESTS}/robots/vizbot.yaml
  table_a: {{train_camera: realsense_d435i, eval_camera: {MANIFESTS}/cameras/vizbot_spherical.yaml,
             imitation_datasets: [recon]}}
"""
#: ... and a one-trial closed loop driving its imitation and full-ExAug policies.
TABLE_A_AND_CLOSED_LOOP = TABLE_A + f"""\
  closed_loop: {{robot: {MANIFESTS}/robots/vizbot.yaml, camera: {MANIFESTS}/cameras/vizbot_spherical.yaml,
                 policies: [imitation, full], settings: {{kinds: [gs], envs_per_kind: 1, trials: 1}}}}
"""


def stages_named(plan, name):
    return [st for st in plan.stages if st.name == name]


def test_render_params_reach_the_clouds_stage_and_only_the_keys_each_stage_uses(tmp_path):
    run = write_run(tmp_path, "  render: {height_band: [0.1, 0.5], cloud_radius: 3.0, flying_ratio: 4.0, "
                              "method: nearest, max_incidence_deg: 82.0}")
    plan = build_plan(load_run_manifest(run))
    (clouds,) = stages_named(plan, "clouds")
    (render,) = stages_named(plan, "render")
    assert clouds.params["height_band"] == [0.1, 0.5] and clouds.params["cloud_radius"] == 3.0
    # back-projection params reach both stages, so both back-project alike
    assert clouds.params["flying_ratio"] == render.params["flying_ratio"] == 4.0
    assert clouds.params["max_incidence_deg"] == render.params["max_incidence_deg"] == 82.0
    assert render.params["method"] == "nearest"
    assert "height_band" not in render.params and "method" not in clouds.params


@pytest.mark.parametrize("params, key", [
    ("  render: {heigth_band: [0.1, 0.5]}", "params.render.heigth_band"),
    ("  depth: {max_depth: 80.0}", "params.depth.max_depth"),
    ("  train: {stpes: 10}", "params.train.stpes"),
    ("  train: {model: {widht: 0.5}}", "params.train.model.widht"),
    ("  train: {steps: -3}", "params.train.steps"),
    ("  train: {shards: [a.zarr]}", "params.train.shards"),
    ("  export: {format: gnm}", "params.export"),
    ("  evaluate: {samples: 10}", "params.evaluate"),
    ("  clouds: {height_band: [0.1, 0.5]}", "params.clouds"),
])
def test_a_setting_no_stage_reads_is_a_manifest_error_naming_file_and_key(tmp_path, params, key):
    run = write_run(tmp_path, params)  # no experiments: params.train is checked all the same
    with pytest.raises(ManifestError) as e:
        build_plan(load_run_manifest(run))
    assert str(run) in str(e.value) and f"'{key}'" in str(e.value)
    res = CliRunner().invoke(main, ["status", str(run)])
    assert res.exit_code == 2 and key in res.output and "Traceback" not in res.output


def test_run_device_reaches_depth_render_and_training_without_changing_fingerprints(tmp_path):
    exp = TABLE_A
    run = load_run_manifest(write_run(tmp_path, experiments=exp))
    cpu, gpu = build_plan(run), build_plan(run, device="cuda:1")
    assert {st.device for st in stages_named(gpu, "depth") + stages_named(gpu, "render")
            + stages_named(gpu, "train")} == {"cuda:1"}
    assert {st.device for st in stages_named(cpu, "render")} == {"cpu"}
    assert [st.fingerprint() for st in cpu.stages] == [st.fingerprint() for st in gpu.stages]
    train = stages_named(gpu, "train")[0]
    cfg = train._trainer_config()
    assert cfg["device"] == "cuda:1" and cfg["name"] == train.out.name


def test_training_state_lives_in_the_stages_own_partial_folder(tmp_path):
    exp = TABLE_A
    plan = build_plan(load_run_manifest(write_run(tmp_path, experiments=exp)))
    for st in stages_named(plan, "train"):
        assert st.state_dir("policy").parent.parent == st.partial_dir


def test_closed_loop_drives_the_table_a_policies_and_refuses_unknown_settings(tmp_path):
    exp = TABLE_A_AND_CLOSED_LOOP
    plan = build_plan(load_run_manifest(write_run(tmp_path, experiments=exp)))
    nav = {st.out.name: st for st in plan.stages if st.out.parent.name == "closed_loop"}
    assert set(nav) == {"maps", "imitation", "full", "replay", "random", "predictors"}
    trained = {st.out: st for st in stages_named(plan, "train")}
    for name in ("imitation", "full"):
        pol = nav[name].inputs["policy"]
        assert pol.producer is trained[pol.path]  # the run folder, whose report the runner checks
    assert plan.stages.index(nav["full"]) > plan.stages.index(pol.producer)
    # the offline predictors of the closed loop's own policies are ranked against its trial sets
    ranks, evaluate = nav["predictors"], stages_named(plan, "evaluate")[0]
    assert ranks.inputs["eval"].producer is evaluate
    assert {k: v.producer for k, v in ranks.inputs.items() if k != "eval"} == \
        {"navigate:imitation": nav["imitation"], "navigate:full": nav["full"]}
    assert [m["label"] for m in evaluate.config["closed_loop_methods"]] == ["imitation", "full"]
    bad = write_run(tmp_path / "bad", experiments=exp.replace("trials: 1", "trails: 1"))
    with pytest.raises(ManifestError, match="experiments.closed_loop.settings"):
        build_plan(load_run_manifest(bad))


def test_closed_loop_train_retrains_its_policies_for_its_steps_on_its_datasets_only(tmp_path):
    exp = TABLE_A_AND_CLOSED_LOOP.replace("policies: [imitation, full],",
                                          "policies: [imitation, full], train: {steps: 7, datasets: [recon]},")
    plan = build_plan(load_run_manifest(write_run(tmp_path, experiments=exp)))
    nav = {st.out.name: st for st in plan.stages if st.out.parent.name == "closed_loop"}
    trained = {st.out: st for st in stages_named(plan, "train")}
    table_a = {st.out.name: st for st in trained.values()}
    for name, row in (("imitation", "imitation"), ("full", "full-realsense_d435i")):
        own = trained[nav[name].inputs["policy"].path]
        assert own.out.name == f"{row}-closed-loop" and own.config["train"]["steps"] == 7
        assert set(own.inputs) == set(table_a[row].inputs)  # same camera and datasets (recon is all)
        assert own.config["variant"] == table_a[row].config["variant"]
    # Table I[a] keeps its own policies
    assert "imitation" in table_a and table_a["imitation"].config["train"].get("steps") != 7
    bad = write_run(tmp_path / "bad", experiments=exp.replace("steps: 7, datasets: [recon]", "steps: 7, datasets: [gs]"))
    with pytest.raises(ManifestError, match="experiments.closed_loop.train.datasets"):
        build_plan(load_run_manifest(bad))


def test_every_produced_input_is_its_producers_output(tmp_path):
    """The runner checks a produced input's own report (``<path>/_stage.json``) before running a
    stage: an input pointing inside its producer's output (say ``train/full/model.pt``) would never
    count as finished."""
    exp = TABLE_A_AND_CLOSED_LOOP
    plan = build_plan(load_run_manifest(write_run(tmp_path, experiments=exp)))
    produced = [(st, inp) for st in plan.stages for inp in st.inputs.values() if inp.producer is not None]
    assert produced
    for st, inp in produced:
        assert inp.path == inp.producer.out, f"{st.label}: input {inp.path} is not {inp.producer.label}'s output"
        assert plan.stages.index(inp.producer) < plan.stages.index(st)


def write_eval_dataset(root: Path, name: str = "recon_eval", clutter: float = 4.0) -> Path:
    p = root / "m" / f"{name}.yaml"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(f"""\
name: {name}
format: recon
source: ../raw/{name}
rate: 4.0
robot: {MANIFESTS}/robots/vizbot.yaml
camera: {MANIFESTS}/cameras/recon_elp_640.yaml
synth: {{seed: 100, episodes: 2, frames: 10, clutter: {clutter}}}
""")
    return p


def test_paper_setting_trains_exaug_for_the_evaluation_camera_and_scores_true_views_of_held_out_worlds(tmp_path):
    ev = write_eval_dataset(tmp_path)
    exp = f"""\
experiments:
  robot: {MANIFESTS}/robots/vizbot.yaml
  table_a: {{eval_camera: {MANIFESTS}/cameras/vizbot_spherical.yaml, eval_datasets: [{ev}],
             train_camera: realsense_d435i, imitation_datasets: [recon]}}
"""
    plan = build_plan(load_run_manifest(write_run(tmp_path, experiments=exp)))
    trained = {st.out.name: st for st in stages_named(plan, "train")}
    # the paper's setting (ExAug for the evaluation camera) and the cross-camera robustness test,
    # sharing the source-view policies
    assert set(trained) == {"imitation", "no-aug", "no-geo-vizbot_spherical", "full-vizbot_spherical",
                            "no-geo-realsense_d435i", "full-realsense_d435i"}
    for name in ("full-vizbot_spherical", "no-geo-vizbot_spherical"):
        (shard,) = trained[name].inputs.values()
        assert shard.producer.name == "render" and shard.producer.config["camera"]["name"] == "vizbot_spherical"
    for name in ("imitation", "no-aug"):
        assert all(i.producer.config["camera"] is None for i in trained[name].inputs.values())  # source views
    (truth,) = stages_named(plan, "truth-render")
    assert truth.out == tmp_path / "out" / "truth" / "vizbot_spherical" / "recon_eval.zarr"
    assert truth.config["camera"]["mount"]["xyz"] == [0.1, 0.0, 0.55]
    assert 0.35 in truth.config["radii"]  # the evaluation robot's r_s
    # the held-out worlds: their own synth (seed 100, clutter) and true depth, never a training input
    depth = truth.inputs["depth"].producer
    assert depth.config["estimator"] == "gt"
    (synth_ev,) = [st for st in stages_named(plan, "synth") if st.label == "synth:recon_eval"]
    assert synth_ev.config["seed"] == 100 and synth_ev.config["clutter"] == 4.0
    trained_on = {i.producer.inputs["episodes"].path for st in trained.values() for i in st.inputs.values()}
    assert truth.inputs["episodes"].path not in trained_on
    (ev_stage,) = stages_named(plan, "evaluate")
    assert set(k for k in ev_stage.inputs if k.startswith("eval_p:")) == {"eval_p:recon_eval"}
    assert [m["label"] for m in ev_stage.config["methods_paper"]] == [
        "Random", "Imitation Learning", "ExAug wo data aug.", "ExAug wo geo. loss", "ExAug (full)"]
    assert ev_stage.config["methods_paper"][-1]["policies"] == ["full-vizbot_spherical"]
    assert ev_stage.config["methods"][-1]["policies"] == ["full-realsense_d435i"]


def test_an_evaluation_dataset_must_be_synthetic_and_named_apart(tmp_path):
    ev = write_eval_dataset(tmp_path, name="recon")  # the training dataset's name
    exp = f"""\
experiments:
  robot: {MANIFESTS}/robots/vizbot.yaml
  table_a: {{eval_camera: {MANIFESTS}/cameras/vizbot_spherical.yaml, eval_datasets: [{ev}],
             imitation_datasets: [recon]}}
"""
    with pytest.raises(ManifestError, match=r"experiments.table_a.eval_datasets\[0\]"):
        load_run_manifest(write_run(tmp_path, experiments=exp))
    with pytest.raises(ManifestError, match="experiments.table_a"):
        load_run_manifest(write_run(tmp_path / "none", experiments=exp.replace(f"eval_datasets: [{ev}],", "")))


def test_the_oracle_row_trains_full_exaug_on_the_evaluation_cameras_true_views_of_the_training_worlds(tmp_path):
    ev = write_eval_dataset(tmp_path)
    train = write_eval_dataset(tmp_path, name="recon_s", clutter=0.0)  # a synthetic training dataset
    run = tmp_path / "m" / "run.yaml"
    run.write_text(f"""\
out: ../out
datasets: [{train}]
target_cameras: [{MANIFESTS}/cameras/realsense_d435i.yaml]
experiments:
  robot: {MANIFESTS}/robots/vizbot.yaml
  table_a: {{eval_camera: {MANIFESTS}/cameras/vizbot_spherical.yaml, eval_datasets: [{ev}],
             imitation_datasets: [recon_s], oracle: true, steps: 5}}
  closed_loop: {{robot: {MANIFESTS}/robots/vizbot.yaml, camera: {MANIFESTS}/cameras/vizbot_spherical.yaml,
                 policies: [full, oracle], settings: {{kinds: [recon], envs_per_kind: 1, trials: 1}}}}
""")
    plan = build_plan(load_run_manifest(run))
    trained = {st.out.name: st for st in stages_named(plan, "train")}
    oracle, full = trained["oracle-vizbot_spherical"], trained["full-vizbot_spherical"]
    (shard,) = oracle.inputs.values()
    truth = shard.producer
    assert truth.name == "truth-render" and truth.out == tmp_path / "out" / "truth" / "vizbot_spherical" / "recon_s.zarr"
    assert truth.inputs["depth"].producer.config["estimator"] == "gt"
    # the training worlds' own episodes (the run's ingest), not a second ingest of them
    (full_shard,) = full.inputs.values()
    assert truth.inputs["episodes"].path == full_shard.producer.inputs["episodes"].path
    assert len([st for st in stages_named(plan, "ingest") if st.label == "ingest:recon_s"]) == 1
    # same variant, steps and settings as full ExAug: only the views differ
    assert oracle.config == full.config
    (ev_stage,) = stages_named(plan, "evaluate")
    assert ev_stage.config["methods_paper"][-1] == {"label": "Oracle (true views of the evaluation camera)",
                                                    "policies": ["oracle-vizbot_spherical"]}
    nav = {st.out.name: st for st in plan.stages if st.out.parent.name == "closed_loop"}
    assert nav["oracle"].inputs["policy"].producer is oracle
    # the oracle needs worlds to ray-cast: a recorded (non-synthetic) training dataset is refused
    bad = write_run(tmp_path / "real", experiments=TABLE_A.replace("imitation_datasets: [recon]",
                                                                   "imitation_datasets: [recon], oracle: true"))
    recorded = bad.parent / "recon.yaml"
    recorded.write_text("\n".join(ln for ln in recorded.read_text().splitlines() if not ln.startswith("synth:")))
    (bad.parent.parent / "raw" / "recon").mkdir(parents=True, exist_ok=True)
    with pytest.raises(ManifestError, match="experiments.table_a.oracle"):
        load_run_manifest(bad)


def test_exaug_train_on_a_run_manifest_trains_its_first_target_cameras_shards(tmp_path):
    """`exaug train RUN_MANIFEST`: its params.train on OUT/shards/<first target camera>/<dataset>.zarr,
    into OUT/train/<name>; the trainer itself is handed the resolved config (it reads no run manifest)."""
    from exaug.commands import load_train_config
    from exaug.pipeline.layout import shard_path, train_path

    run_file = write_run(tmp_path, params="  train: {steps: 3, name: quick}")
    run = load_run_manifest(run_file)
    cfg = load_train_config(run_file)
    assert [s["path"] for s in cfg["shards"]] == [str(shard_path(run.out, "realsense_d435i", "recon"))]
    assert cfg["out"] == str(train_path(run.out, "quick")) and cfg["steps"] == 3


@pytest.mark.parametrize("run_lens, want", [(None, "both"), ("front", "front"), ("rear", "rear")])
def test_a_runs_lens_sets_every_gs_datasets_lens_and_no_other_datasets_config(tmp_path, run_lens, want):
    """The embedded GS keeps both lenses; a run's ``lens`` (the front-lens ablation) replaces it for
    the GS ingest only: the other datasets' stages keep their fingerprints."""
    write_recon_dataset(tmp_path / "m")
    run = tmp_path / "m" / "run.yaml"
    run.write_text(f"""\
out: ../out
datasets: [recon.yaml, {MANIFESTS}/datasets/gs_synth.yaml]
target_cameras: [{MANIFESTS}/cameras/vizbot_spherical.yaml]
{f"lens: {run_lens}" if run_lens else ""}
""")
    plan = build_plan(load_run_manifest(run))
    ingests = {st.config["name"]: st for st in stages_named(plan, "ingest")}
    assert ingests["gs"].config["options"]["lens"] == want
    base = {st.config["name"]: st for st in stages_named(build_plan(load_run_manifest(write_run(tmp_path / "base"))),
                                                          "ingest")}
    assert ingests["recon"].config == base["recon"].config
    with pytest.raises(ManifestError, match="lens"):
        run.write_text(run.read_text().replace(f"lens: {run_lens}" if run_lens else "out:", "lens: left\nout:"))
        load_run_manifest(run)
