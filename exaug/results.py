"""``exaug results RUN_MANIFEST DEST``: publish a finished run's evidence into a folder to commit.

`make paper` ends with it: the tables a user reads without running anything (``results/paper/``)::

    DEST/tables.md, tables.json          OUT/eval/: Table I[a], I[c] and the conditioning probe
    DEST/conditioning.png                OUT/eval/: the Fig. 6 analogue
    DEST/closed_loop/tables.md, .json    OUT/closed_loop/tables/: Table I[b], Table II, Fig. 5
    DEST/closed_loop/paths_*.png         the gap world's paths (Fig. 5)
    DEST/pictures/*.png                  OUT/pictures/: a contact sheet per shard
    DEST/provenance.json                 commit, command, machine, and per-stage compute time
    DEST/README.md                       the same, for reading

Compute time is summed from every stage's ``_stage.json`` (``timings.total_s``, the time the stage
took when it ran), so a resumed or partly cached run still reports what its outputs cost.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
from pathlib import Path

import click

from exaug.app import build_plan
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.cliutil import handle_errors
from exaug.pipeline.errors import InputError
from exaug.pipeline.layout import (
    CLOSED_LOOP_DIR,
    CLOSED_LOOP_TABLES_DIR,
    PICTURES_DIR,
    TABLES_MD,
    closed_loop_dir,
    eval_dir,
    pictures_dir,
)


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def cpu_name() -> str:
    """The CPU model (``/proc/cpuinfo``'s model name) and core count, for the figures' provenance."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    return f"{name}, {os.cpu_count()} cores"


def stage_times(out: Path, outputs: set[Path] | None = None) -> list[dict]:
    """Every finished stage under ``out`` (only those whose output folder is in ``outputs``, the
    run's plan, when given: a manifest edited mid-run leaves other stages' folders behind): label,
    kind, seconds it took, finish time (sorted by it)."""
    rows = []
    for p in sorted(out.rglob("_stage.json")):
        if outputs is not None and p.parent.resolve() not in outputs:
            continue
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        rows.append({"label": d.get("label") or d.get("stage"), "stage": d.get("stage"),
                     "seconds": float((d.get("timings") or {}).get("total_s") or 0.0),
                     "finished": d.get("finished")})
    return sorted(rows, key=lambda r: r["finished"] or "")


def publish(out: Path, dest: Path, manifest: Path, command: str, wall_s: float | None = None,
            commit: str | None = None, outputs: set[Path] | None = None) -> dict:
    """Copy the run's tables, plots and closed-loop summary from ``out`` to ``dest``; write the
    provenance.  ``commit``: the code the run ran (default: HEAD now; `make paper` passes the
    commit it started from, since the tree may move on while a long run works).  Returns
    provenance.json's content."""
    tables = eval_dir(out) / TABLES_MD
    if not tables.is_file():
        raise InputError(tables, "expected the evaluate stage's tables (run the manifest first)")
    dest.mkdir(parents=True, exist_ok=True)
    for name in ("tables.md", "tables.json", "conditioning.png"):
        if (eval_dir(out) / name).is_file():
            shutil.copy2(eval_dir(out) / name, dest / name)
    cl = closed_loop_dir(out) / CLOSED_LOOP_TABLES_DIR
    if (cl / TABLES_MD).is_file():
        (dest / CLOSED_LOOP_DIR).mkdir(exist_ok=True)
        for p in sorted(cl.iterdir()):
            if p.suffix in (".md", ".json", ".png") and not p.name.startswith("_"):
                shutil.copy2(p, dest / CLOSED_LOOP_DIR / p.name)
    pics = pictures_dir(out)
    if pics.is_dir():
        (dest / PICTURES_DIR).mkdir(exist_ok=True)
        for p in sorted(pics.glob("*.png")):
            shutil.copy2(p, dest / PICTURES_DIR / p.name)
    repo = Path(__file__).resolve().parents[1]
    times = stage_times(out, outputs)
    by_kind: dict[str, float] = {}
    for r in times:
        by_kind[r["stage"]] = by_kind.get(r["stage"], 0.0) + r["seconds"]
    import torch  # lazy: loads torch

    prov = {
        "command": command, "manifest": str(manifest), "commit": commit or _git(["rev-parse", "HEAD"], repo),
        # code changes in the tree at publish time (documentation and results/ do not count)
        "dirty": bool(_git(["status", "--porcelain", "--untracked-files=no", "--", ".", ":!*.md", ":!results"], repo)),
        "machine": cpu_name(), "python": platform.python_version(), "torch": torch.__version__,
        "wall_s": wall_s, "compute_s": round(sum(r["seconds"] for r in times), 1),
        "compute_s_by_stage": {k: round(v, 1) for k, v in sorted(by_kind.items(), key=lambda kv: -kv[1])},
        "first_finished": times[0]["finished"] if times else None,
        "last_finished": times[-1]["finished"] if times else None, "stages": len(times),
    }
    (dest / "provenance.json").write_text(json.dumps(prov, indent=2) + "\n")
    lines = [f"# {manifest.stem}: the evidence run's outputs", "",
             f"Made by `{command}` at commit `{prov['commit']}`{' (with uncommitted changes)' if prov['dirty'] else ''} "
             f"on {prov['machine']} (torch {prov['torch']}).", "",
             f"- {prov['stages']} stages, compute time {prov['compute_s'] / 60:.1f} min (the sum of each stage's own "
             "time, from its `_stage.json`)" + (f"; the wall time of the `{command}` invocation that finished it {wall_s / 60:.1f} min (a resumed run counts only its last invocation)" if wall_s else ""),
             f"- stages finished between {prov['first_finished']} and {prov['last_finished']}", "",
             "| stage | minutes |", "|---|---|"]
    lines += [f"| {k} | {v / 60:.1f} |" for k, v in prov["compute_s_by_stage"].items()]
    files = ["`tables.md` / `tables.json` (Table I[a], I[c], the conditioning probe)"]
    if (dest / "conditioning.png").is_file():
        files.append("`conditioning.png` (Fig. 6)")
    if (dest / CLOSED_LOOP_DIR / "tables.json").is_file():
        exps = [k for k in json.loads((dest / CLOSED_LOOP_DIR / "tables.json").read_text()) if k != "significance"]
        files.append(f"`closed_loop/` (the closed-loop tables: {', '.join(exps)}; paths_*.png)")
    if (dest / PICTURES_DIR).is_dir():
        files.append("`pictures/` (a contact sheet per shard)")
    lines += ["", "Files: " + ", ".join(files) + ".", ""]
    (dest / "README.md").write_text("\n".join(lines))
    return prov


@click.command("results")
@click.argument("run_manifest", type=click.Path(dir_okay=False, exists=True))
@click.argument("dest", type=click.Path(file_okay=False))
@click.option("--command", "command", default=None, help="The command that made the run (default: exaug run ...).")
@click.option("--wall-s", type=float, default=None, help="Wall time of that command [s], if measured.")
@click.option("--commit", default=None, help="The commit the run ran (default: HEAD).")
@handle_errors
def results_cmd(run_manifest, dest, command, wall_s, commit):
    """Publish a finished run's tables, plots and provenance into DEST (e.g. results/paper)."""
    run = load_run_manifest(run_manifest)
    outputs = {Path(st.out).resolve() for st in build_plan(run).stages}
    prov = publish(run.out, Path(dest), Path(run_manifest), command or f"exaug run {run_manifest}", wall_s, commit,
                   outputs)
    click.echo(f"published {run.out} -> {dest} (commit {prov['commit']}, compute {prov['compute_s'] / 60:.1f} min)")
