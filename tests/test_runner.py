"""The stage runner: cache hits, selective reruns, kill-and-resume, reports."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from exaug.pipeline.executors import LocalExecutor
from exaug.pipeline.runner import run_stage, summary_table

sys.path.insert(0, str(Path(__file__).parent))
from toy_stage import chain  # noqa: E402


def tree_digest(path: Path) -> dict:
    """Bytes of every file of a store except the run report (which holds timings)."""
    out = {}
    for root, _dirs, files in os.walk(path):
        for name in files:
            if name == "_stage.json":
                continue
            p = Path(root) / name
            out[p.relative_to(path).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_second_run_is_a_cache_hit(tmp_path):
    a, b = chain(tmp_path)
    assert [run_stage(s, progress=False).status for s in (a, b)] == ["ran", "ran"]
    a2, b2 = chain(tmp_path)
    assert [run_stage(s, progress=False).status for s in (a2, b2)] == ["cached", "cached"]
    assert a2.status() == "done"


def test_changing_one_param_reruns_that_stage_and_its_dependants_only(tmp_path):
    a, b = chain(tmp_path)
    run_stage(a, progress=False)
    run_stage(b, progress=False)
    # b's own param changes: a stays cached, b reruns.
    a2, b2 = chain(tmp_path)
    b2.params["n_parts"] = 4
    b2._fp = None
    assert run_stage(a2, progress=False).status == "cached"
    assert run_stage(b2, progress=False).status == "ran"
    # a's param changes: both rerun, and b sees a's new output.
    a3, b3 = chain(tmp_path, scale=2.0)
    assert b3.status() == "stale"
    assert run_stage(a3, progress=False).status == "ran"
    assert run_stage(b3, progress=False).status == "ran"


def test_report_records_fingerprint_params_counts_and_timings(tmp_path):
    a, _ = chain(tmp_path)
    out = run_stage(a, progress=False)
    rep = json.loads((tmp_path / "a.zarr" / "_stage.json").read_text())
    assert rep["fingerprint"] == a.fingerprint()
    assert rep["params"]["n_parts"] == 6
    assert rep["counts"] == {"frames_in": 600, "frames_out": 600}
    assert rep["skipped"] == []
    assert rep["timings"]["total_s"] >= 0
    assert "toy:a.zarr" in summary_table([out])


def test_downstream_refuses_unfinished_input(tmp_path):
    from exaug.pipeline.errors import StageError

    _, b = chain(tmp_path)
    with pytest.raises(StageError, match="not finished"):
        run_stage(b, progress=False)


def test_process_pool_gives_the_same_bytes_as_serial(tmp_path):
    a, _ = chain(tmp_path / "serial")
    run_stage(a, progress=False)
    p, _ = chain(tmp_path / "pool")
    run_stage(p, LocalExecutor(2), progress=False)
    assert tree_digest(tmp_path / "serial" / "a.zarr") == tree_digest(tmp_path / "pool" / "a.zarr")


def test_killed_run_resumes_and_matches_an_uninterrupted_run(tmp_path):
    clean = tmp_path / "clean"
    script = str(Path(__file__).parent / "toy_stage.py")
    subprocess.run([sys.executable, script, str(clean)], check=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, script, str(killed)], env=dict(os.environ, EXAUG_TOY_DELAY="0.4"))
    # Wait until some partitions are published, then SIGKILL mid-stage.
    deadline = time.time() + 60
    parts = None
    while time.time() < deadline:
        partial = list(killed.glob(".a.zarr.partial-*/parts/*/_part.json")) if killed.exists() else []
        if len(partial) >= 2:
            parts = partial
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert parts, "the run never published a partition"
    assert not (killed / "a.zarr").exists(), "a killed stage must not publish its output"

    # Resume: finished partitions are reused, the rest run, the bytes equal the clean run's.
    a, b = chain(killed)
    out = run_stage(a, progress=False)
    assert out.report["resumed_partitions"] >= 2
    run_stage(b, progress=False)
    assert tree_digest(killed / "a.zarr") == tree_digest(clean / "a.zarr")
    assert tree_digest(killed / "b.zarr") == tree_digest(clean / "b.zarr")
    assert not list(killed.glob(".*partial-*")), "partial work is cleaned up after publishing"
