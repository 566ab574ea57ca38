"""Source checksums (``exaug ingest --checksums``, a dataset manifest's ``checksums``): damage
that JPEG decoders cannot see is caught where the dataset ships a sha256sum list."""

from __future__ import annotations

import hashlib

import pytest
import yaml
from click.testing import CliRunner
from fixtures_formats import write_gnm_traj
from test_ingest_errors import ROBOT, N, cam

from exaug.cli import main
from exaug.pipeline.errors import InputError
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import stage_from_args


def sums(root, names) -> str:
    """What ``cd root && sha256sum NAMES`` prints."""
    return "".join(f"{hashlib.sha256((root / n).read_bytes()).hexdigest()}  {n}\n" for n in names)


def flip_in_scan(path) -> None:
    """One bit flipped in the last quarter of the JPEG's entropy-coded data: it still decodes,
    without a warning from the decoder (checked below), but its pixels are not the recorded ones."""
    b = bytearray(path.read_bytes())
    b[len(b) * 3 // 4] ^= 0x10
    path.write_bytes(bytes(b))


@pytest.fixture
def gnm(tmp_path):
    src = tmp_path / "src"
    for t in ("t0", "t1"):
        write_gnm_traj(src, t, frames=N, seed=ord(t[1]))
    names = [f"{t}/{k}.jpg" for t in ("t0", "t1") for k in range(N)] + ["t0/traj_data.pkl", "./t1/traj_data.pkl"]
    (tmp_path / "SHA256SUMS").write_text(sums(src, [n.removeprefix("./") for n in names]).replace(
        "  t1/traj_data.pkl", "  ./t1/traj_data.pkl"))
    return src, tmp_path / "SHA256SUMS"


def _stage(src, out, checksums):
    return stage_from_args("gnm", src, out, cam(64, 48), ROBOT, 4.0, options={"checksums": checksums},
                           params={"min_episode_frames": 2})


def test_every_listed_file_is_verified_and_an_intact_dataset_ingests(gnm, tmp_path):
    src, listing = gnm
    rep = run_stage(_stage(src, tmp_path / "out.zarr", listing), progress=False).report
    assert rep["counts"]["files_verified"] == 2 * N + 2
    assert EpisodeStore(tmp_path / "out.zarr").n_frames == 2 * N


def test_a_changed_file_that_decodes_cleanly_is_refused_by_its_checksum(gnm, tmp_path):
    src, listing = gnm
    flip_in_scan(src / "t1" / "3.jpg")
    # without the list the flip passes: it is exactly the damage the list is for
    assert run_stage(_stage(src, tmp_path / "plain.zarr", None), progress=False).report["counts"]["frames_bad"] == 0
    with pytest.raises(InputError, match=r"t1/3\.jpg: sha256 .* as .*SHA256SUMS lists it, got .*changed"):
        run_stage(_stage(src, tmp_path / "out.zarr", listing), progress=False)
    assert not (tmp_path / "out.zarr").exists()
    rep = run_stage(_stage(src, tmp_path / "skip.zarr", listing), on_error="skip", progress=False).report
    c = rep["counts"]
    assert c["sources_skipped"] == 1 and c["frames_in"] == c["frames_out"] + c["frames_skipped"] == 2 * N
    assert [s["source"] for s in rep["skipped"]] == ["t1"]


def test_a_listed_file_that_is_missing_or_a_link_is_refused(gnm, tmp_path):
    src, listing = gnm
    jpg = src / "t0" / "2.jpg"
    original = jpg.read_bytes()
    jpg.unlink()
    jpg.symlink_to(src / "t0" / "1.jpg")
    with pytest.raises(InputError, match=r"t0/2\.jpg: a regular file, as .* lists it"):
        run_stage(_stage(src, tmp_path / "a.zarr", listing), progress=False)
    jpg.unlink()
    jpg.write_bytes(original)
    listing.write_text(listing.read_text() + "0" * 64 + "  t0/notes.txt\n")
    with pytest.raises(InputError, match=r"t0/notes\.txt: the file .* lists; it is missing"):
        run_stage(_stage(src, tmp_path / "b.zarr", listing), progress=False)


@pytest.mark.parametrize("line", ["not a checksum", "abc  t0/0.jpg", "0" * 64 + "  ../outside.jpg",
                                  "0" * 64 + "  /etc/passwd"])
def test_a_malformed_list_is_one_line_naming_the_list_and_line(gnm, tmp_path, line):
    src, listing = gnm
    listing.write_text(listing.read_text() + line + "\n")
    res = CliRunner().invoke(main, ["ingest", "--format", "gnm", "--src", str(src), "--out", str(tmp_path / "o.zarr"),
                                    "--camera", str(_yaml(tmp_path, "cam", cam(64, 48))),
                                    "--robot", str(_yaml(tmp_path, "robot", ROBOT)), "--rate", "4",
                                    "--checksums", str(listing)])
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output and f"{listing}: line {2 * N + 3}:" in res.output, res.output


def test_the_list_content_is_part_of_the_fingerprint(gnm, tmp_path):
    src, listing = gnm
    before = _stage(src, tmp_path / "o.zarr", listing).fingerprint()
    listing.write_text(listing.read_text().splitlines(True)[0])
    assert _stage(src, tmp_path / "o.zarr", listing).fingerprint() != before
    assert "checksums" not in _stage(src, tmp_path / "o.zarr", None).config["options"]


def _yaml(tmp_path, name, d):
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(d))
    return p
