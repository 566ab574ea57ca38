"""`exaug results`: a finished run's evidence, published with its commit, command and cost."""

import json

from click.testing import CliRunner

from exaug.cli import main as cli
from exaug.results import publish


def _stage(d, label, stage, seconds, finished):
    d.mkdir(parents=True, exist_ok=True)
    (d / "_stage.json").write_text(json.dumps({"label": label, "stage": stage, "timings": {"total_s": seconds},
                                               "finished": finished}))


def test_publish_copies_the_tables_and_sums_every_stages_own_time(tmp_path):
    out = tmp_path / "out"
    _stage(out / "eval", "evaluate", "evaluate", 30.0, "2026-01-01T10:00:00+0000")
    (out / "eval" / "tables.md").write_text("## Table I[a]\n")
    (out / "eval" / "tables.json").write_text("{}")
    _stage(out / "train" / "full", "train:full", "train", 90.0, "2026-01-01T09:00:00+0000")
    _stage(out / "train" / "full.s1", "train:full.s1", "train", 60.0, "2026-01-01T09:30:00+0000")
    _stage(out / "closed_loop" / "tables", "closed-loop-tables", "closed-loop-tables", 5.0, "2026-01-01T11:00:00+0000")
    (out / "closed_loop" / "tables" / "tables.md").write_text("### table_b\n")
    (out / "closed_loop" / "tables" / "paths_fig5_x.png").write_bytes(b"png")
    prov = publish(out, tmp_path / "results", tmp_path / "paper.yaml", "make paper", wall_s=200.0)
    dest = tmp_path / "results"
    assert (dest / "tables.md").read_text() == "## Table I[a]\n"
    assert (dest / "closed_loop" / "tables.md").is_file() and (dest / "closed_loop" / "paths_fig5_x.png").is_file()
    assert not (dest / "closed_loop" / "_stage.json").exists()
    assert prov["compute_s"] == 185.0 and prov["compute_s_by_stage"]["train"] == 150.0
    assert prov["first_finished"].startswith("2026-01-01T09:00") and prov["last_finished"].startswith("2026-01-01T11")
    assert prov["command"] == "make paper" and prov["wall_s"] == 200.0 and "cores" in prov["machine"]
    assert json.loads((dest / "provenance.json").read_text()) == prov
    assert "`make paper`" in (dest / "README.md").read_text()


def test_results_of_an_unfinished_run_is_a_clear_error(tmp_path):
    from pathlib import Path

    run = tmp_path / "run.yaml"
    demo = Path(__file__).resolve().parents[1] / "manifests" / "datasets" / "gs_synth.yaml"
    run.write_text(f"name: r\nout: out\ndatasets: [{demo}]\n")
    res = CliRunner().invoke(cli, ["results", str(run), str(tmp_path / "dest")])
    assert res.exit_code != 0 and "tables.md" in res.output and "Traceback" not in res.output


def test_only_the_plans_stages_count_toward_the_runs_cost(tmp_path):
    out = tmp_path / "out"
    _stage(out / "eval", "evaluate", "evaluate", 30.0, "2026-01-01T10:00:00+0000")
    (out / "eval" / "tables.md").write_text("## Table I[a]\n")
    _stage(out / "shards" / "dropped_camera" / "gs.zarr", "render:dropped_camera/gs", "render", 500.0,
           "2026-01-01T09:00:00+0000")  # a camera taken out of the manifest: its folder stays behind
    prov = publish(out, tmp_path / "results", tmp_path / "paper.yaml", "make paper",
                   outputs={(out / "eval").resolve()})
    assert prov["compute_s"] == 30.0 and prov["stages"] == 1 and "render" not in prov["compute_s_by_stage"]
