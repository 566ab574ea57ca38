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
                                            ("webdataset", "camera_name", "../cam")])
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
