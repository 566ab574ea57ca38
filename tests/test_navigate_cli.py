"""``exaug navigate``: a trained run folder drives the navigator in the simulator, end to end."""

from __future__ import annotations

import json

import torch
from click.testing import CliRunner

from exaug.pipeline.manifests import shipped_manifest
from exaug.stages.navigate import navigate_cmd
from exaug.trainer.policy import Policy


def _tiny_run(folder):
    folder.mkdir()
    torch.manual_seed(0)
    model = Policy(n_steps=4, width=0.125, hidden=16, cond="scales")
    torch.save({"config": {"variant": "full", "image_size": [32, 32]}, "policy_config": model.config,
                "model": model.state_dict(), "step": 1, "input_size": [32, 32]}, folder / "model.pt")
    return folder


def test_navigate_runs_a_policy_and_a_baseline_and_resumes(tmp_path):
    run = _tiny_run(tmp_path / "tiny")
    args = ["--policy", str(run), "--controller", "replay", "--robot", str(shipped_manifest("robots", "vizbot.yaml")),
            "--camera", str(shipped_manifest("cameras", "vizbot_cam.yaml")), "--worlds", "gs", "--envs", "1",
            "--trials", "1", "--route-m", "4", "--out", str(tmp_path / "out")]
    res = CliRunner().invoke(navigate_cmd, args)
    assert res.exit_code == 0, res.output
    # the table says which navigator drove each row (a run folder without mask.png: no mask)
    assert "| tiny | confirmed | off | all | 1 |" in res.output and "| replay | – | – | all | 1 |" in res.output
    t = json.loads((tmp_path / "out" / "tiny" / "trials" / "gs-00-t0" / "trial.json").read_text())
    assert t["policy"]["input_size"] == [32, 32] and t["navigator"]["settings"]["n_t"] == 5
    assert t["navigator"]["settings"]["localisation"] == "confirmed"
    assert t["navigator"]["settings"]["backoff"] == 0.0  # the paper's pivot only, unless asked
    # an old run folder records no training conditioning: dt 0.5 s, nothing to warn about
    assert t["navigator"]["conditioning"]["dt"] == 0.5 and t["conditioning_warnings"] == []
    assert t["steps"] > 0 and set(t["metrics"]) >= {"GA", "CF", "TC", "SPL", "time_s", "path_length_m"}
    for f in ("birdseye.png", "video.mp4"):
        assert (tmp_path / "out" / "tiny" / "trials" / "gs-00-t0" / f).stat().st_size > 0
    # replay from the map's own start retraces the map: goal, no collision
    r = json.loads((tmp_path / "out" / "replay" / "trials" / "gs-00-t0" / "trial.json").read_text())
    assert r["metrics"]["GA"] and r["metrics"]["CF"]
    # a second run finds every stage done
    res2 = CliRunner().invoke(navigate_cmd, args)
    assert res2.exit_code == 0 and res2.output.count(": cached") == 3, res2.output


def test_a_policy_folder_whose_name_clashes_is_refused_before_anything_runs(tmp_path):
    """Results are filed under the folder's name: a folder named like a built-in controller, or two
    folders of one name, would silently replace another method's results."""
    base = ["--robot", str(shipped_manifest("robots", "vizbot.yaml")),
            "--camera", str(shipped_manifest("cameras", "vizbot_cam.yaml")), "--out", str(tmp_path / "out")]
    random_run = _tiny_run(tmp_path / "random")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    twins = [_tiny_run(tmp_path / "a" / "pol"), _tiny_run(tmp_path / "b" / "pol")]
    for args, words in ((["--policy", str(random_run), "--controller", "random"], "built-in random"),
                        (["--policy", str(twins[0]), "--policy", str(twins[1])], "another --policy")):
        res = CliRunner().invoke(navigate_cmd, args + base)
        assert res.exit_code == 2 and words in res.output and "Traceback" not in res.output, res.output
    assert not (tmp_path / "out").exists()


def test_backoff_is_recorded_with_the_trials_and_a_negative_speed_is_refused(tmp_path):
    run = _tiny_run(tmp_path / "tiny")
    base = ["--policy", str(run), "--robot", str(shipped_manifest("robots", "vizbot.yaml")),
            "--camera", str(shipped_manifest("cameras", "vizbot_cam.yaml")), "--worlds", "gs", "--envs", "1",
            "--trials", "1", "--route-m", "2"]
    res = CliRunner().invoke(navigate_cmd, base + ["--backoff", "-0.1", "--out", str(tmp_path / "bad")])
    assert res.exit_code == 2 and "--backoff" in res.output and not (tmp_path / "bad").exists(), res.output
    res = CliRunner().invoke(navigate_cmd, base + ["--backoff", "0.1", "--out", str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    t = json.loads((tmp_path / "out" / "tiny" / "trials" / "gs-00-t0" / "trial.json").read_text())
    assert t["navigator"]["settings"]["backoff"] == 0.1
