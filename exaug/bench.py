"""``make bench``: every measured figure, in one table and bench.json.

Each part of the data flow owns a ``bench()`` function next to its code that
returns a flat dict ``{figure_name: number}`` (medians over repeats, ratios against
a reference measured in the same run) and optionally ``"tables": {name: markdown}``.
This module only runs them, writes ``bench.json`` (with the machine: CPU model and
instruction sets, cores, the load average before and after) and prints the figures;
``exaug.figures`` turns that file into docs/figures.md (``make bench`` runs both).

    python -m exaug.bench --out bench.json [--only splat,ingest]
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import subprocess
import sys
import time
import traceback

import click

from exaug.figures import cpu_model
from exaug.pipeline.machine import keep_freed_memory

#: part -> "module:function"; the order is the data flow's.
BENCHES = {
    "machine": "exaug.pipeline.machine:bench",  # this machine's sgemm and memory bandwidth, first
    "cameras": "exaug.pipeline.cameras:bench",
    "synth": "exaug.stages.synth:bench",
    "ingest": "exaug.stages.ingest_bench:bench",
    "ingest_damage": "exaug.stages.ingest_bench:damage_bench",
    "depth": "exaug.stages.depth:bench",
    "splat": "exaug.pipeline.splat:bench",
    "viewsynth": "exaug.pipeline.viewsynth:bench",
    "render": "exaug.stages.render:bench",
    "fidelity": "exaug.stages.fidelity:bench",
    "trainer": "exaug.trainer.bench:bench",
    "navigate": "exaug.stages.navigate:bench",
    "reproducibility": "exaug.reproducibility:bench",
}


def _commit() -> str | None:
    try:
        res = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
    except OSError:
        return None
    return (res.stdout.strip() or None) if res.returncode == 0 else None


def machine() -> dict:
    import torch  # lazy: loads torch

    model, flags = cpu_model()
    return {"python": platform.python_version(), "torch": torch.__version__, "cpus": os.cpu_count(),
            "cpu": model, "cpu_flags": flags, "cuda": torch.cuda.is_available(),
            "platform": platform.platform(), "commit": _commit(),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "load_average_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


@click.command()
@click.option("--out", default="bench.json", show_default=True)
@click.option("--only", default="", help="Comma-separated parts to run (default: all).")
def main(out, only):
    keep_freed_memory()  # as every exaug command and worker runs: the figures are the pipeline's
    started = time.perf_counter()
    parts = [p for p in BENCHES if not only or p in only.split(",")]
    results: dict = {"machine": machine(), "figures": {}, "tables": {}, "errors": {}}
    for part in parts:
        module, fn = BENCHES[part].split(":")
        t0 = time.perf_counter()
        click.echo(f"bench {part} ...", err=True)
        try:
            figures = getattr(importlib.import_module(module), fn)()
        except Exception as e:  # noqa: BLE001 - a failing bench is reported, and fails the run
            results["errors"][part] = f"{type(e).__name__}: {e}"
            traceback.print_exc()
            continue
        tables = figures.pop("tables", {}) if isinstance(figures, dict) else {}
        for k, v in figures.items():
            results["figures"][f"{part}.{k}"] = v
        for k, v in tables.items():
            results["tables"][f"{part}.{k}"] = v
        results["figures"][f"{part}.bench_seconds"] = round(time.perf_counter() - t0, 1)
    results["machine"]["wall_s"] = round(time.perf_counter() - started, 1)
    results["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    with open(out, "w") as fh:
        json.dump(results, fh, indent=2, sort_keys=True)
    width = max((len(k) for k in results["figures"]), default=10)
    click.echo(f"\n{'figure':<{width}}  value")
    click.echo(f"{'-' * width}  -----")
    for k, v in results["figures"].items():
        click.echo(f"{k:<{width}}  {v:.4g}" if isinstance(v, float) else f"{k:<{width}}  {v}")
    for name, md in results["tables"].items():
        click.echo(f"\n## {name}\n{md}")
    for part, err in results["errors"].items():
        click.echo(f"\nFAILED {part}: {err}", err=True)
    click.echo(f"\nwrote {out}")
    sys.exit(1 if results["errors"] else 0)


if __name__ == "__main__":
    main()
