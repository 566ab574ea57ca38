"""Nothing outside what exaug owns is changed, and wrong data never passes (issue 27, the serious cases).

Each test plants what a careless or hostile user would (a name with ``../`` or a newline, a
symlink where exaug creates or deletes, a file a store does not list, an ``--out`` over an input)
and checks the promise: one line naming the path and what was wrong, exit 1 or 2, nothing lost and
nothing written outside exaug's own outputs.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from exaug.cli import main
from exaug.trainer.synthetic import write_synthetic_shard

sys.path.insert(0, str(Path(__file__).parent))
from fixtures_formats import write_recon  # noqa: E402


def tree(root: Path) -> dict:
    """Every path under ``root`` (links not followed) with its bytes' digest (files) or its kind."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            out[rel] = f"link -> {p.readlink()}"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[rel] = "dir"
    return out


def refused(res, code: int, *words: str) -> None:
    """One error line (no traceback) with the expected exit code, naming ``words``."""
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output, res.output
    errors = [line for line in res.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, res.output
    for w in words:
        assert w in errors[0], (w, res.output)


@pytest.fixture
def recon(tmp_path):
    """A RECON-layout source and the ingest arguments for it, minus --out."""
    src = tmp_path / "src"
    write_recon(src, name="jackal_2019-08-02-16-23-30_0_r00", frames=10)
    cam = {"model": "pinhole", "width": 80, "height": 60, "fx": 40.0, "fy": 40.0, "cx": 39.5, "cy": 29.5,
           "mount": {"xyz": [0.2, 0.0, 0.5], "rpy": [0.0, 0.0, 0.0]}}
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(cam))
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump({"radius": 0.25, "v_max": 1.0, "w_max": 1.5}))
    args = ["ingest", "--format", "recon", "--src", str(src), "--camera", str(tmp_path / "cam.yaml"),
            "--robot", str(tmp_path / "robot.yaml"), "--min-episode-frames", "2", "--width", "32", "--height", "16"]
    return src, args


# ----------------------------------------------------------------------------
# 1. A stored name never becomes a path outside --out or a line of a config


@pytest.mark.parametrize("name", ["../../x", "a\nb: 1", ".hidden", "a/b"])
def test_ingest_refuses_a_name_that_is_not_a_plain_name(recon, tmp_path, name):
    _src, args = recon
    before = tree(tmp_path)
    res = CliRunner().invoke(main, args + ["--rate", "4", "--name", name, "--out", str(tmp_path / "ep.zarr")])
    refused(res, 2, "--name", "expected a name of letters")
    assert tree(tmp_path) == before  # no store, no lock, no partial folder


def test_ingest_refuses_an_out_whose_name_is_not_a_plain_name(recon, tmp_path):
    """Without --name the store's name is the dataset's: it gets the same check."""
    _src, args = recon
    res = CliRunner().invoke(main, args + ["--rate", "4", "--out", str(tmp_path / "a\nb.zarr")])
    refused(res, 2, "--out", "expected a name of letters")


@pytest.mark.parametrize("fmt,attr,value", [("webdataset", "dataset", "../../escaped"),
                                            ("gnm", "dataset", "gs\ninjected: 1"),
                                            ("webdataset", "camera_name", "../cam"),
                                            ("lerobot", "camera_name", "../cam")])
def test_export_refuses_a_shard_whose_stored_name_would_leave_out_or_break_a_config(tmp_path, fmt, attr, value):
    """A shard's attributes are untrusted: one written elsewhere, or by an exaug that did not check
    --name, must not make the export write outside --out or inject a line into data_config.yaml."""
    shard = write_synthetic_shard(tmp_path / "work" / "s.zarr", episodes=2, frames=4, size=(8, 8), with_truth=False,
                                  **{"dataset" if attr == "dataset" else "camera_name": value})
    (tmp_path / "work" / "export").mkdir()
    before = tree(tmp_path)
    res = CliRunner().invoke(main, ["export", "--shard", str(shard), "--format", fmt,
                                    "--out", str(tmp_path / "work" / "export" / "out")])
    refused(res, 1, str(shard), f"attribute '{attr}'", repr(value))
    assert tree(tmp_path) == before


# ----------------------------------------------------------------------------
# 7. --rate is checked as the manifest checks it


@pytest.mark.parametrize("rate", ["nan", "inf", "-3", "0"])
def test_ingest_refuses_a_rate_that_is_not_a_positive_finite_number(recon, tmp_path, rate):
    _src, args = recon
    before = tree(tmp_path)
    res = CliRunner().invoke(main, args + ["--rate", rate, "--out", str(tmp_path / "ep.zarr")])
    refused(res, 2, "--rate", "expected a")
    assert tree(tmp_path) == before


# ----------------------------------------------------------------------------
# 4, 5. A link planted where the runner creates or deletes is refused, never followed


@pytest.fixture
def victim(tmp_path):
    """A folder and a file of the user's, outside any output."""
    v = tmp_path / "victim"
    v.mkdir()
    (v / "thesis.tex").write_text("two years of work")
    (v / "notes").mkdir()
    (v / "notes" / "a.txt").write_text("keep me")
    return v


def ingest_args(recon, out: Path) -> list[str]:
    return recon[1] + ["--rate", "4", "--out", str(out)]


@pytest.mark.parametrize("link", ["symbolic", "hard"])
def test_a_link_planted_at_the_lock_is_refused_and_its_target_kept(recon, tmp_path, victim, link):
    import os

    out = tmp_path / "run" / "ep.zarr"
    out.parent.mkdir()
    lock = out.parent / ".ep.zarr.lock"
    target = victim / "thesis.tex"
    os.symlink(target, lock) if link == "symbolic" else os.link(target, lock)
    before = tree(victim)
    res = CliRunner().invoke(main, ingest_args(recon, out))
    refused(res, 2, str(lock), "not exaug's lock file")
    assert tree(victim) == before and not out.exists()


def _fingerprint_of(recon, tmp_path) -> str:
    """The ingest's fingerprint (its partial folder's name), from a run of the same command elsewhere:
    the fingerprint holds no output path."""
    import json

    probe = tmp_path / "probe" / "ep.zarr"
    assert CliRunner().invoke(main, ingest_args(recon, probe)).exit_code == 0
    return json.loads((probe / "_stage.json").read_text())["fingerprint"]


def test_a_link_planted_at_the_partial_folder_is_refused_and_its_target_kept(recon, tmp_path, victim):
    fp = _fingerprint_of(recon, tmp_path)
    out = tmp_path / "run" / "ep.zarr"
    out.parent.mkdir()
    partial = out.parent / f".ep.zarr.partial-{fp[:16]}"
    partial.symlink_to(victim, target_is_directory=True)
    before = tree(victim)
    res = CliRunner().invoke(main, ingest_args(recon, out))
    refused(res, 2, str(partial), "symbolic link")
    assert tree(victim) == before and not out.exists()


def test_a_link_planted_inside_the_partial_folder_is_refused_and_its_target_kept(recon, tmp_path, victim):
    fp = _fingerprint_of(recon, tmp_path)
    out = tmp_path / "run" / "ep.zarr"
    partial = out.parent / f".ep.zarr.partial-{fp[:16]}"
    partial.mkdir(parents=True)
    (partial / "tmp").symlink_to(victim, target_is_directory=True)  # the runner empties tmp/ on resume
    before = tree(victim)
    res = CliRunner().invoke(main, ingest_args(recon, out))
    refused(res, 2, str(partial / "tmp"), "symbolic link")
    assert tree(victim) == before and not out.exists()


def test_a_link_named_like_another_fingerprints_partial_folder_is_not_followed(recon, tmp_path, victim):
    """Obsolete partial folders are deleted; a link with such a name is left alone, and so is its target."""
    out = tmp_path / "run" / "ep.zarr"
    out.parent.mkdir()
    (out.parent / ".ep.zarr.partial-0000000000000000").symlink_to(victim, target_is_directory=True)
    before = tree(victim)
    assert CliRunner().invoke(main, ingest_args(recon, out)).exit_code == 0
    assert tree(victim) == before


def test_an_output_that_is_a_link_is_not_the_stages_own(recon, tmp_path):
    """A link to an episode store is not replaced as the stage's own stale output: it is refused."""
    real = tmp_path / "real" / "ep.zarr"
    assert CliRunner().invoke(main, ingest_args(recon, real)).exit_code == 0
    before = tree(real)
    link = tmp_path / "ep.zarr"
    link.symlink_to(real, target_is_directory=True)
    res = CliRunner().invoke(main, recon[1] + ["--rate", "5", "--out", str(link)])  # another fingerprint
    refused(res, 2, str(link), "not a folder", "--overwrite")
    assert tree(real) == before


# ----------------------------------------------------------------------------
# 6. exaug verify checks the tree both ways, reads only the store's own regular files, and binds
#    _files.json to _stage.json


@pytest.fixture
def shard(tmp_path):
    return Path(write_synthetic_shard(tmp_path / "s.zarr", episodes=2, frames=12, size=(16, 12), with_truth=False))


def verify(*paths):
    return CliRunner().invoke(main, ["verify", *map(str, paths)])


def test_verify_refuses_a_valid_chunk_file_the_manifest_does_not_list(shard, tmp_path):
    """An all-False collision array has no chunk; a valid one added beside it makes every frame a
    collision for zarr, and verify must say so (a copy or rsync without --delete leaves such files)."""
    import shutil

    import numpy as np
    import zarr

    from exaug.pipeline.stores import ShardStore

    assert verify(shard).exit_code == 0
    col = shard / "data" / "collision"
    assert not [p for p in col.rglob("*") if p.name != "zarr.json" and p.is_file()], "all fill: no chunk file"
    # A valid chunk: written by zarr into a copy of the array's own metadata, then copied in.
    donor = tmp_path / "donor"
    donor.mkdir()
    shutil.copy(col / "zarr.json", donor / "zarr.json")
    arr = zarr.open_array(str(donor), mode="r+")
    arr[:] = True
    chunks = [p for p in donor.rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert chunks
    for src in chunks:
        dst = col / src.relative_to(donor)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, dst)
    assert np.asarray(ShardStore(shard).data["collision"][:]).all()  # what a reader would now train on
    res = verify(shard)
    assert res.exit_code == 1, res.output
    rel = chunks[0].relative_to(donor).as_posix()
    assert f"array data/collision: chunk file {rel} is not listed in _files.json" in res.output, res.output


def test_verify_reads_no_link_fifo_or_path_outside_the_store(shard, tmp_path):
    import json
    import os

    from exaug.pipeline.integrity import manifest_digest

    secret = tmp_path / "secret.txt"
    secret.write_text("not the store's")
    m = json.loads((shard / "_files.json").read_text())
    m["files"]["../secret.txt"] = {"size": secret.stat().st_size, "sha256": hashlib.sha256(b"not the store's").hexdigest()}
    m["files"]["fifo"] = {"size": 0, "sha256": hashlib.sha256(b"").hexdigest()}
    m["files"]["zero"] = {"size": 0, "sha256": hashlib.sha256(b"").hexdigest()}
    (shard / "_files.json").write_text(json.dumps(m))
    rep = json.loads((shard / "_stage.json").read_text())
    rep["file_manifest"]["sha256"] = manifest_digest(shard)  # a consistent but hostile pair
    (shard / "_stage.json").write_text(json.dumps(rep))
    os.mkfifo(shard / "fifo")
    (shard / "zero").symlink_to("/dev/zero")
    (shard / "data" / "out").symlink_to(tmp_path, target_is_directory=True)
    res = verify(shard)  # a read of the FIFO or /dev/zero would hang here
    assert res.exit_code == 1, res.output
    assert "file '../secret.txt' is recorded with a path outside the store (not read)" in res.output
    assert "file fifo is a FIFO, not a regular file" in res.output
    assert "file zero is a symbolic link, not a regular file" in res.output
    assert "array data: chunk file out is a symbolic link: an output holds regular files only" in res.output


def test_verify_refuses_a_files_json_that_its_stage_report_does_not_record(shard):
    import json

    m = json.loads((shard / "_files.json").read_text())
    rel = next(r for r in m["files"] if r.startswith("data/image/c"))
    (shard / rel).write_bytes(b"\0" * 7)
    m["files"][rel] = {"size": 7, "sha256": hashlib.sha256(b"\0" * 7).hexdigest()}  # the damage, "recorded"
    (shard / "_files.json").write_text(json.dumps(m))
    res = verify(shard)
    assert res.exit_code == 1, res.output
    assert "_files.json does not match the sha256 its _stage.json records" in res.output, res.output


def test_the_runner_records_the_manifest_digest_and_verify_passes_its_outputs(recon, tmp_path):
    import json

    from exaug.pipeline.integrity import manifest_digest

    out = tmp_path / "ep.zarr"
    assert CliRunner().invoke(main, ingest_args(recon, out)).exit_code == 0
    assert json.loads((out / "_stage.json").read_text())["file_manifest"]["sha256"] == manifest_digest(out)
    res = verify(out)
    assert res.exit_code == 0 and "ok" in res.output and "note" not in res.output, res.output


# ----------------------------------------------------------------------------
# 2, 3. train and depth-train get the runner's output checks


@pytest.fixture
def train_config(tmp_path):
    """A tiny train config on one synthetic shard; returns (config path, shard)."""
    shard = write_synthetic_shard(tmp_path / "shards" / "gs.zarr", episodes=2, frames=12, size=(16, 16),
                                  with_truth=False)
    cfg = {"shards": [str(shard)], "steps": 1, "batch_size": 2, "image_size": [16, 16], "workers": 0,
           "model": {"width": 0.25, "hidden": 8}, "log_every": 1, "checkpoint_every": 1, "threads": 1}
    (tmp_path / "train.yaml").write_text(yaml.safe_dump(cfg))
    return tmp_path / "train.yaml", shard


@pytest.mark.parametrize("where,how", [("shard", "is the input"), ("inside", "lies inside the input")])
def test_train_refuses_an_out_that_is_or_lies_inside_its_input_shard(train_config, where, how):
    config, shard = train_config
    before = tree(shard)
    out = shard if where == "shard" else shard / "run"
    res = CliRunner().invoke(main, ["train", str(config), "--out", str(out)])
    refused(res, 2, str(out), how, "destroy that input")
    assert tree(shard) == before


def test_train_refuses_a_foreign_folder_and_an_episode_store_and_keeps_them(train_config, recon, tmp_path):
    config, _shard = train_config
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "config.json").write_text('{"robot": "jackal"}')  # a source dataset's own config.json
    episodes = tmp_path / "ep.zarr"
    assert CliRunner().invoke(main, ingest_args(recon, episodes)).exit_code == 0
    for out, what in ((dataset, "not an exaug output"), (episodes, "another stage ('ingest'")):
        before = tree(out)
        res = CliRunner().invoke(main, ["train", str(config), "--out", str(out)])
        refused(res, 2, str(out), what, "--overwrite")
        assert tree(out) == before


def test_train_overwrite_replaces_a_foreign_folder_and_its_own_run_resumes_without_it(train_config, tmp_path):
    config, _shard = train_config
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("old")
    res = CliRunner().invoke(main, ["train", str(config), "--out", str(out), "--overwrite"])
    assert res.exit_code == 0, res.output
    assert (out / "model.pt").is_file() and not (out / "notes.txt").exists()
    res = CliRunner().invoke(main, ["train", str(config), "--out", str(out)])  # its own run: found finished
    assert res.exit_code == 0, res.output


def test_depth_train_refuses_its_input_store_and_a_folder_with_a_users_model(recon, tmp_path):
    episodes = tmp_path / "ep.zarr"
    assert CliRunner().invoke(main, ingest_args(recon, episodes)).exit_code == 0
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "model.pt").write_bytes(b"a user's model")
    for out, words in ((episodes, ("is the input", "destroy that input")),
                       (episodes / "run", ("lies inside the input",)),
                       (mine, ("not an exaug output", "--overwrite"))):
        before = tree(episodes), tree(mine)
        res = CliRunner().invoke(main, ["depth-train", "--episodes", str(episodes), "--out", str(out),
                                        "--arch", "small", "--steps", "1", "--device", "cpu"])
        refused(res, 2, str(out), *words)
        assert (tree(episodes), tree(mine)) == before


def _plant_summary(path: Path, kind: str, victim: Path) -> None:
    import os

    if kind == "not-json":
        path.write_text("garbage{")
    elif kind == "json-list":
        path.write_text("[1, 2]")
    elif kind == "another-tools-json":
        path.write_text('{"tool": "other", "epochs": 3}')
    elif kind == "link":
        path.symlink_to(victim)
    elif kind == "fifo":
        os.mkfifo(path)


SUMMARIES = ["not-json", "json-list", "another-tools-json", "link", "fifo"]


def config_for(trainer: str, train_config) -> Path:
    """``train_config``'s config for ``trainer`` (DVMPC's steps are per phase)."""
    config, shard = train_config
    if trainer == "train":
        return config
    cfg = {"shards": [str(shard)], "steps": {"predictor": 1, "traversability": 1, "policy": 1}, "batch_size": 2,
           "image_size": [16, 16], "n_steps": 2, "workers": 0, "threads": 1,
           "model": {"width": 0.25, "levels": 1, "hidden": 8}}
    path = config.with_name("dvmpc.yaml")
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("trainer", ["train", "dvmpc-train"])
@pytest.mark.parametrize("kind", SUMMARIES)
def test_a_foreign_train_json_in_a_trainers_run_folder_is_refused_naming_it_and_kept(train_config, tmp_path,
                                                                                     trainer, kind):
    """A run folder of the trainer (its config.json) whose train.json is not the trainer's summary
    (damaged, another tool's): one line naming the file, exit 1; a link or a FIFO there is refused
    with the run folder's check, exit 2.  The folder, the file and a link's target unchanged (no
    hang on a FIFO)."""
    import json

    _config, shard = train_config
    out = tmp_path / "run"
    out.mkdir()
    own = ({"variant": "full", "shards": [str(shard)], "steps": 1, "seed": 0} if trainer == "train" else
           {"shards": [str(shard)], "steps": {"predictor": 1, "traversability": 1, "policy": 1}, "seed": 0,
            "n_steps": 2, "trav_radius": 0.35})
    (out / "config.json").write_text(json.dumps(own))
    victim = tmp_path / "victim.json"
    victim.write_text('{"mine": true}')
    _plant_summary(out / "train.json", kind, victim)
    before = tree(out), victim.read_bytes()
    res = CliRunner().invoke(main, [trainer, str(config_for(trainer, train_config)), "--out", str(out)])
    if kind in ("link", "fifo"):
        refused(res, 2, str(out / "train.json"), "symbolic link" if kind == "link" else "not a regular file")
    else:
        refused(res, 1, str(out / "train.json"), "move it away")
    assert (tree(out), victim.read_bytes()) == before


def _own_run_folder(trainer: str, out: Path, shard: Path) -> None:
    """What makes ``out`` a run folder of ``trainer`` (its config.json, depth-train's checkpoint.pt)."""
    import json

    out.mkdir()
    (out / "checkpoints").mkdir()
    if trainer == "depth-train":
        (out / "checkpoint.pt").write_bytes(b"not read before the folder is checked")
    else:
        (out / "config.json").write_text(json.dumps(
            {"variant": "full", "shards": [str(shard)], "steps": 1, "seed": 0} if trainer == "train" else
            {"shards": [str(shard)], "steps": {"predictor": 1, "traversability": 1, "policy": 1}, "seed": 0,
             "n_steps": 2, "trav_radius": 0.35}))


@pytest.mark.parametrize("trainer", ["train", "dvmpc-train", "depth-train"])
@pytest.mark.parametrize("at", ["checkpoints/latest.pt.tmp", "model.pt", "checkpoints", "fifo"])
def test_a_link_planted_in_a_trainers_run_folder_is_refused_and_its_target_kept(train_config, recon, tmp_path,
                                                                                trainer, at):
    """A trainer writes its run folder's files by name (a checkpoint's .tmp, model.pt); a link planted
    at one (or at checkpoints/) would be written through: refused, exit 2, naming the link; the
    link's target unchanged.  A FIFO there is refused too (a write to it would block)."""
    import os

    _config, shard = train_config
    out = tmp_path / "run"
    _own_run_folder(trainer, out, shard)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "latest.pt.tmp").write_text("a user's file")
    target = victim if at == "checkpoints" else victim / "latest.pt.tmp"
    if at == "checkpoints":
        os.rmdir(out / "checkpoints")
        (out / "checkpoints").symlink_to(victim)
    elif at == "fifo":
        os.mkfifo(out / "checkpoints" / "latest.pt.tmp")
    else:
        (out / at).symlink_to(target)
    before = tree(victim), tree(out)
    if trainer == "depth-train":
        episodes = tmp_path / "ep.zarr"
        assert CliRunner().invoke(main, ingest_args(recon, episodes)).exit_code == 0
        args = ["depth-train", "--episodes", str(episodes), "--arch", "small", "--steps", "1", "--device", "cpu"]
    else:
        args = [trainer, str(config_for(trainer, train_config))]
    res = CliRunner().invoke(main, args + ["--out", str(out)])
    where = out / ("checkpoints/latest.pt.tmp" if at == "fifo" else at)
    refused(res, 2, str(where), "not a regular file" if at == "fifo" else "is a symbolic link")
    assert (tree(victim), tree(out)) == before


@pytest.mark.parametrize("kind", ["not-json", "another-tools-json"])
def test_a_folder_holding_only_a_foreign_train_json_is_not_a_trainers_to_replace(train_config, tmp_path, kind):
    out = tmp_path / "run"
    out.mkdir()
    _plant_summary(out / "train.json", kind, tmp_path)
    before = tree(out)
    for trainer in ("train", "dvmpc-train"):
        res = CliRunner().invoke(main, [trainer, str(config_for(trainer, train_config)), "--out", str(out)])
        refused(res, 2, str(out), "not an exaug output", "--overwrite")
        assert tree(out) == before


def test_dvmpc_train_refuses_its_input_shard_and_a_foreign_folder_and_keeps_them(train_config, tmp_path):
    config, shard = config_for("dvmpc-train", train_config), train_config[1]
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "config.json").write_text('{"robot": "jackal"}')  # a source dataset's own config.json
    for out, code, words in ((shard, 2, ("is the input", "destroy that input")),
                             (shard / "run", 2, ("lies inside the input",)),
                             (dataset, 2, ("not an exaug output", "--overwrite"))):
        before = tree(shard), tree(dataset)
        res = CliRunner().invoke(main, ["dvmpc-train", str(config), "--out", str(out)])
        refused(res, code, str(out), *words)
        assert (tree(shard), tree(dataset)) == before


def test_evaluate_refuses_its_input_shard_and_a_foreign_folder_and_keeps_them(train_config, tmp_path):
    """evaluate --out (its config's out) gets the runner's output checks too: never its shard or a
    folder inside it, never a folder with a user's own tables.json unless --overwrite."""
    config, shard = train_config
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "tables.json").write_text('{"my": "numbers"}')
    for out, words in ((shard, ("is the input", "destroy that input")), (shard / "eval", ("lies inside the input",)),
                       (mine, ("not an exaug output", "--overwrite"))):
        cfg = tmp_path / "eval.yaml"
        cfg.write_text(yaml.safe_dump({"out": str(out), "shards": [str(shard)], "samples": 4, "batch_size": 4,
                                       "robot": {"name": "vizbot", "radius": 0.35, "w_max": 0.8},
                                       "methods": [{"label": "Random", "kind": "random"}]}))
        before = tree(shard), tree(mine)
        res = CliRunner().invoke(main, ["evaluate", str(cfg)])
        refused(res, 2, str(out), *words)
        assert (tree(shard), tree(mine)) == before


# ----------------------------------------------------------------------------
# Hangs: a frame file that is a FIFO or a link to /dev/zero is refused by name, never read


@pytest.mark.parametrize("kind", ["fifo", "dev-zero"])
def test_a_frame_file_that_is_not_a_regular_file_is_refused_without_reading_it(tmp_path, kind):
    import os

    from fixtures_formats import write_gnm_traj

    from exaug.pipeline.manifests import validate_camera

    src = tmp_path / "src"
    t = write_gnm_traj(src, "traj", frames=6)
    jpg = t["dir"] / "0.jpg"
    jpg.unlink()
    os.mkfifo(jpg) if kind == "fifo" else jpg.symlink_to("/dev/zero")
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(validate_camera(
        {"model": "kannala_brandt", "width": 64, "height": 48, "fx": 25.6, "fy": 25.6, "cx": 32, "cy": 24})))
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump({"radius": 0.25, "v_max": 2.0, "w_max": 1.5}))
    res = CliRunner().invoke(main, ["ingest", "--format", "gnm", "--src", str(src), "--out", str(tmp_path / "o.zarr"),
                                    "--camera", str(tmp_path / "cam.yaml"), "--robot", str(tmp_path / "robot.yaml"),
                                    "--rate", "4"])
    refused(res, 1, f"{jpg} frame 0", "a readable JPEG file (a regular file), got a")
    assert not (tmp_path / "o.zarr").exists()


@pytest.mark.parametrize("kind", ["fifo", "dev-zero"])
@pytest.mark.parametrize("which", ["gnm-traj_data.pkl", "recon-hdf5", "kitti-times.txt", "checksums-list"])
def test_a_source_file_that_is_not_a_regular_file_is_refused_without_reading_it(tmp_path, kind, which):
    """Not only frames: a trajectory pickle, a RECON file (which h5py would open and block on), a
    KITTI text file and a --checksums list that are a FIFO or a link to /dev/zero are refused by
    name, exit 1, never read (no hang, no unbounded read); nothing is written."""
    import os

    from fixtures_formats import write_gnm_traj, write_kitti

    from exaug.pipeline.manifests import validate_camera

    src = tmp_path / "src"
    robot = {"radius": 0.25, "v_max": 2.0, "w_max": 1.5}
    extra = []
    if which.startswith("recon"):
        write_recon(src, frames=6)
        write_recon(src, name="jackal_2019-08-02-16-23-30_0_r01", frames=6)
        bad = src / "recon_release" / "jackal_2019-08-02-16-23-30_0_r01.hdf5"
        fmt, camera = "recon", {"model": "pinhole", "width": 80, "height": 60, "fx": 40.0, "fy": 40.0,
                                "cx": 39.5, "cy": 29.5}
        extra = ["--rate", "4"]
    elif which.startswith("kitti"):
        fx = write_kitti(src, frames=6, size=(124, 38))
        bad = fx["seq_dir"] / "times.txt"
        fmt, camera = "kitti", {"model": "pinhole", "width": 124, "height": 38, "fx": 60.0, "fy": 60.0,
                                "cx": 62.0, "cy": 19.0, "mount": {"xyz": [0, 0, 1.65]}}
        robot = {"radius": 0.9, "v_max": 12.0, "w_max": 0.6}
    else:
        t = write_gnm_traj(src, "traj", frames=6)
        fmt, camera = "gnm", {"model": "kannala_brandt", "width": 64, "height": 48, "fx": 25.6, "fy": 25.6,
                              "cx": 32, "cy": 24}
        extra = ["--rate", "4"]
        bad = t["dir"] / "traj_data.pkl" if which.startswith("gnm") else tmp_path / "SHA256SUMS"
        if which == "checksums-list":
            extra += ["--checksums", str(bad)]
    if bad.exists():
        bad.unlink()
    os.mkfifo(bad) if kind == "fifo" else bad.symlink_to("/dev/zero")
    (tmp_path / "cam.yaml").write_text(yaml.safe_dump(validate_camera(camera)))
    (tmp_path / "robot.yaml").write_text(yaml.safe_dump(robot))
    res = CliRunner().invoke(main, ["ingest", "--format", fmt, "--src", str(src), "--out", str(tmp_path / "o.zarr"),
                                    "--camera", str(tmp_path / "cam.yaml"), "--robot", str(tmp_path / "robot.yaml"),
                                    "--min-episode-frames", "2", *extra])
    refused(res, 1, str(bad), "(a regular file), got a " + ("FIFO" if kind == "fifo" else "device"))
    assert not (tmp_path / "o.zarr").exists()


def test_a_writer_waiting_on_a_stopped_lock_holder_stops_naming_its_pid(tmp_path):
    """A second writer does not hang behind a holder that is stopped (SIGSTOP): it gives up after
    the grace time naming the PID and how to resume it, and the output is not touched."""
    import os
    import signal
    import subprocess
    import time

    from exaug.pipeline.errors import OutputError
    from exaug.pipeline.runner import output_lock

    out = tmp_path / "x.zarr"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from pathlib import Path; from exaug.pipeline.runner import output_lock\n"
        f"with output_lock(Path({str(out)!r}), 'holder'):\n"
        "    print('locked', flush=True); time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        os.kill(holder.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(OutputError, match=rf"locked by PID {holder.pid} .* stopped .*kill -CONT {holder.pid}"):
            with output_lock(out, "second", stopped_grace_s=1.0):
                pytest.fail("took a lock that a stopped process holds")
        assert time.monotonic() - t0 < 10
        assert not out.exists()
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    with output_lock(out, "third", stopped_grace_s=1.0):  # the holder's death released it
        pass


@pytest.mark.parametrize("entry", ["../outside", "a/../../outside", "/tmp/abs", ".."])
def test_a_split_entry_that_is_a_path_is_refused_and_nothing_outside_src_is_read(tmp_path, entry):
    """traj_names.txt names trajectory folders of the dataset root; an entry that is a path would
    ingest a folder outside --src that the input fingerprint does not cover."""
    from fixtures_formats import write_gnm_traj, write_splits

    data = tmp_path / "gnm"
    write_gnm_traj(data, "t0", frames=6)
    write_gnm_traj(tmp_path, "outside", frames=6, seed=1)
    write_splits(tmp_path / "splits", "gnm", train=["t0", entry], test=[])
    cam = tmp_path / "cam.yaml"
    cam.write_text(yaml.safe_dump({"model": "pinhole", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0,
                                   "cy": 24.0, "mount": {"xyz": [0.0, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}}))
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump({"radius": 0.2, "v_max": 2.0, "w_max": 1.5}))
    res = CliRunner().invoke(main, ["ingest", "--format", "gnm", "--src", str(data), "--out", str(tmp_path / "g.zarr"),
                                    "--camera", str(cam), "--robot", str(robot), "--rate", "4", "--split", "train",
                                    "--split-dir", str(tmp_path / "splits"), "--name", "gnm"])
    refused(res, 1, "traj_names.txt", "line 2", "a trajectory folder name")
    assert not (tmp_path / "g.zarr").exists()


def test_a_dangling_link_or_a_link_loop_in_a_dataset_costs_only_its_own_source(tmp_path):
    """One broken link does not abort the whole ingest: the source that holds it is judged by its
    reader (skipped under --on-error skip, named under fail); a loop beside the sources is ignored."""
    from fixtures_formats import write_gnm_traj

    src = tmp_path / "src"
    write_gnm_traj(src, "t0", frames=6)
    write_gnm_traj(src, "t1", frames=6, seed=1)
    (src / "t1" / "dangling.jpg").symlink_to(tmp_path / "nonexistent.jpg")
    (src / "loop").symlink_to("loop")
    cam = tmp_path / "cam.yaml"
    cam.write_text(yaml.safe_dump({"model": "pinhole", "width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0,
                                   "cy": 24.0}))
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump({"radius": 0.2, "v_max": 2.0, "w_max": 1.5}))
    args = ["ingest", "--format", "gnm", "--src", str(src), "--camera", str(cam), "--robot", str(robot),
            "--rate", "4", "--min-episode-frames", "2"]
    res = CliRunner().invoke(main, args + ["--out", str(tmp_path / "skip.zarr"), "--on-error", "skip"])
    assert res.exit_code == 0 and "skipped [ingest:skip]" in res.output and "t1" in res.output, res.output
    assert "1 episodes, 6 frames" in res.output, res.output
    refused(CliRunner().invoke(main, args + ["--out", str(tmp_path / "fail.zarr")]), 1, "t1")


def test_a_store_with_no_frames_is_refused_by_the_next_stage_saying_so(recon, tmp_path):
    """Ingest may keep nothing (every episode shorter than --min-episode-frames); the next stage
    then says that, not something about a rate or a pair window derived from the empty store."""
    _src, args = recon
    res = CliRunner().invoke(main, args + ["--rate", "4", "--min-episode-frames", "1000", "--out",
                                           str(tmp_path / "ep.zarr")])
    assert res.exit_code == 0 and "0 episodes, 0 frames" in res.output, res.output
    res = CliRunner().invoke(main, ["depth", "--estimator", "gt", "--episodes", str(tmp_path / "ep.zarr"),
                                    "--out", str(tmp_path / "d.zarr")])
    refused(res, 1, str(tmp_path / "ep.zarr"), "holds no frames", "ingest skipped or cleaned away")
    assert not (tmp_path / "d.zarr").exists()


def test_inspect_writes_no_picture_inside_a_store_and_only_png(shard, tmp_path):
    before = tree(shard)
    for args, words in ((["--out", str(shard / "data" / "x.png")], "inside the store"),
                        (["--ply", str(shard / "cloud.ply"), "--out", str(tmp_path / "x.png")], "inside the store"),
                        (["--out", str(tmp_path / "x.jpeg")], "expected a .png")):
        refused(CliRunner().invoke(main, ["inspect", str(shard), *args]), 2, words)
    assert tree(shard) == before and not (tmp_path / "x.png").exists()


def test_a_recon_file_declaring_more_frames_than_it_holds_is_refused_before_reading(recon, tmp_path):
    """HDF5 keeps unwritten chunks as fill values: a 16 KB file can declare 2^27 frames, and reading
    it whole would allocate gigabytes (an _ArrayMemoryError traceback) before any check."""
    import h5py

    src, args = recon
    f = next((src / "recon_release").glob("*.hdf5"))
    with h5py.File(f, "a") as h:
        del h["jackal/yaw"]
        h.create_dataset("jackal/yaw", shape=(1 << 27,), dtype="f8", chunks=(1 << 16,))  # no chunk written
    assert f.stat().st_size < 1 << 20
    res = CliRunner().invoke(main, args + ["--rate", "4", "--out", str(tmp_path / "ep.zarr")])
    refused(res, 1, str(f), "'jackal/yaw' that its file could hold", "1073741824 bytes")
    assert not (tmp_path / "ep.zarr").exists()


def test_an_out_named_like_a_pattern_deletes_no_other_outputs_partial_work(recon, tmp_path):
    """Obsolete partial folders of an output are found by name; an --out named 'gs*' is a name,
    not a pattern matching another output's partial work."""
    _src, args = recon
    assert CliRunner().invoke(main, args + ["--rate", "4", "--out", str(tmp_path / "ep.zarr")]).exit_code == 0
    other = tmp_path / ".gsX.zarr.partial-0123456789ab"
    (other / "parts").mkdir(parents=True)
    (other / "parts" / "work.npy").write_bytes(b"another output's partial work")
    res = CliRunner().invoke(main, ["depth", "--estimator", "gt", "--episodes", str(tmp_path / "ep.zarr"),
                                    "--out", str(tmp_path / "gs*.zarr")])
    assert (other / "parts" / "work.npy").read_bytes() == b"another output's partial work", res.output
