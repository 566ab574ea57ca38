"""``exaug scale RUN_MANIFEST``: the scale table, measured.

Runs the data stages of a run manifest (ingest, depth, clouds, render per target camera; synth
first where a dataset is synthetic, not measured) once per worker count into its own folder,
``OUT/workers-N/``, and reads what each stage's ``_stage.json`` recorded:

- ``partitions_s`` + ``assembly_s``: seconds of partition work summed over the workers (the compute a
  frame costs), with the assembly pieces that encode ingest's shards after its partitions;
- ``finalize_s`` + ``publish_s``: the driver's serial time (every stage's finalize runs there, then
  the file manifest and the report); partitions that cover whole zarr shards encode them themselves,
  so what is left there is linking their files, the partly covered shards, the small arrays, metadata;
- ``total_s``: the stage's wall time with N workers;
- ``file_manifest.bytes``: what its output store holds.

From these it writes ``OUT/scale.json`` and ``OUT/scale.md``: per stage (render per camera)
milliseconds of work per frame, wall milliseconds per frame with each worker count, the parallel
efficiency of the largest count against one worker, KiB per frame; and an extrapolation to a
corpus of ``--frames`` frames (default: RECON 430k, GO Stanford about 200k, KITTI odometry 00-10
23.2k) rendered for every measured camera, on one machine of this kind, on ``--machines`` of
them, and per stage.  The extrapolation takes each dataset's work per frame measured at the largest
worker count (at full load: its contention included; a dataset of the corpus that was not measured
gets the measured frames' mean), weights it by that dataset's frames in the corpus, divides it by
the cores of all machines (linear across machines: assumed, not measured), and adds the finalize
per frame, which is serial.

A killed measurement resumes: finished stages are cache hits whose reports keep the timings of
the run that made them (so figures from a shared, loaded machine stay what they were: rerun with
a fresh ``--out`` to measure again).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import click

from exaug.app import build_plan
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.cliutil import handle_errors
from exaug.pipeline.executors import make_executor
from exaug.pipeline.ray_cluster import LocalCluster
from exaug.pipeline.runner import run_stage
from exaug.results import cpu_name

#: Stages the table measures, in data-flow order (synth runs first where a dataset is synthetic).
MEASURED = ("ingest", "depth", "clouds", "render")
#: The corpus `make scale` extrapolates to: frames per dataset.
DEFAULT_FRAMES = {"recon": 430_000, "gs": 200_000, "kitti": 23_200}


def stage_row(report: dict) -> dict:
    """One stage's figures from its ``_stage.json``: stage, label, camera (render), frames, partitions,
    partitions_s, finalize_s, total_s [s] and bytes of its output."""
    counts = report.get("counts") or {}
    t = report.get("timings") or {}
    return {
        "stage": report.get("stage"), "label": report.get("label"),
        "camera": (report.get("config") or {}).get("camera_name") if report.get("stage") == "render" else None,
        "frames": int(counts.get("frames_out") or counts.get("frames_in") or 0),
        "partitions": int(report.get("partitions") or 0),
        # parallel work: the partitions, then the assembly pieces (ingest's shards)
        "partitions_s": float(t.get("partitions_s") or 0.0) + float(t.get("assembly_s") or 0.0),
        # serial in the driver: finalize, then the file manifest (publish_s; absent in older reports)
        "finalize_s": float(t.get("finalize_s") or 0.0) + float(t.get("publish_s") or 0.0),
        "total_s": float(t.get("total_s") or 0.0),
        "bytes": int((report.get("file_manifest") or {}).get("bytes") or 0),
    }


def measure(run_manifest: Path, out: Path, workers: int, executor: str = "process", address: str | None = None,
            partition_frames: int | None = None, device: str = "cpu", progress: bool = True) -> list[dict]:
    """Run the data stages of ``run_manifest`` with ``workers`` workers into ``out`` (its own folder,
    not the manifest's ``out``); the :func:`stage_row` of each measured stage."""
    run = dataclasses.replace(load_run_manifest(run_manifest), out=Path(out).resolve(), experiments=None)
    plan = build_plan(run, device=device)
    ex = make_executor(workers, kind=executor, address=address, partition_frames=partition_frames)
    rows = []
    try:
        for st in plan.stages:
            if st.name != "synth" and st.name not in MEASURED:
                continue  # the plan's pictures: not a data stage
            run_stage(st, ex, progress=progress)
            if st.name in MEASURED:
                rows.append(stage_row(st.report()))
    finally:
        if executor == "ray" and address is None:
            import ray  # lazy: loads ray

            ray.shutdown()  # the next worker count starts its own local Ray with its CPUs
    return rows


def _key(row: dict) -> str:
    return f"render ({row['camera']})" if row["stage"] == "render" else row["stage"]


def summarise(runs: dict[int, list[dict]]) -> list[dict]:
    """Per stage (render per camera), over the datasets: frames, KiB per frame, ms of partition work per
    frame and of finalize per frame (at the largest worker count), wall ms per frame for each worker
    count, and the parallel efficiency of the largest count (wall of one worker / (N * wall of N);
    None without a one-worker run)."""
    ns = sorted(runs)
    top = ns[-1]
    out = []
    keys = list(dict.fromkeys(_key(r) for r in runs[top]))
    for k in keys:
        agg = {}
        for n in ns:
            rs = [r for r in runs[n] if _key(r) == k]
            f = sum(r["frames"] for r in rs)
            agg[n] = {"frames": f, "work": sum(r["partitions_s"] for r in rs), "fin": sum(r["finalize_s"] for r in rs),
                      "wall": sum(r["total_s"] for r in rs), "bytes": sum(r["bytes"] for r in rs),
                      "partitions": sum(r["partitions"] for r in rs)}
        a = agg[top]
        f = max(a["frames"], 1)
        row = {"stage": k, "frames": a["frames"], "partitions": a["partitions"],
               "kib_per_frame": a["bytes"] / 1024 / f,
               "work_ms_per_frame": 1000 * a["work"] / f, "finalize_ms_per_frame": 1000 * a["fin"] / f,
               "wall_ms_per_frame": {n: 1000 * agg[n]["wall"] / max(agg[n]["frames"], 1) for n in ns},
               "efficiency": None}
        if 1 in agg and top > 1 and agg[top]["wall"] > agg[top]["fin"]:
            w1 = agg[1]["wall"] - agg[1]["fin"]
            wn = agg[top]["wall"] - agg[top]["fin"]
            row["efficiency"] = w1 / (top * wn)
        out.append(row)
    return out


def dataset_of(row: dict) -> str:
    """The dataset a stage row measured, from its label (``depth:gs``, ``render:CAMERA/gs``)."""
    return row["label"].split(":", 1)[-1].rsplit("/", 1)[-1]


def per_dataset(rows: list[dict]) -> dict[str, dict]:
    """Per dataset of one worker count's stage rows: frames (its ingest's, else its largest stage's),
    and per stage (render per camera) and summed over them: ms of work and of driver per frame and
    KiB per frame.  The datasets cost differently per frame (GS's two lens images double its depth
    work), so the corpus is extrapolated dataset by dataset, not at the measured mix."""
    out: dict[str, dict] = {}
    for r in rows:
        d = out.setdefault(dataset_of(r), {"stages": {}})
        f = max(r["frames"], 1)
        d["stages"][_key(r)] = {"frames": r["frames"], "work_ms_per_frame": 1000 * r["partitions_s"] / f,
                                "finalize_ms_per_frame": 1000 * r["finalize_s"] / f,
                                "kib_per_frame": r["bytes"] / 1024 / f}
    for d in out.values():
        stages = d["stages"]
        d["frames"] = stages["ingest"]["frames"] if "ingest" in stages else max(x["frames"] for x in stages.values())
        for k in ("work_ms_per_frame", "finalize_ms_per_frame", "kib_per_frame"):
            d[k] = sum(x[k] for x in stages.values())
    return out


def extrapolate(summary: list[dict], corpus: dict[str, int], machines: list[int], cores: int,
                datasets: dict[str, dict] | None = None) -> dict:
    """Hours for the ``corpus`` (frames per dataset) through every summarised stage (every measured
    camera): partition work / (machines * cores) + finalize (serial), per machine count; and the
    output bytes.  A corpus dataset that was measured (``datasets``, :func:`per_dataset`) costs its
    own per-frame figures; any other costs the measured frames' pooled mean (``summary``), and
    ``basis`` says which each got."""
    datasets = datasets or {}
    pooled = {"work_ms_per_frame": sum(r["work_ms_per_frame"] for r in summary),
              "finalize_ms_per_frame": sum(r["finalize_ms_per_frame"] for r in summary),
              "stages": {r["stage"]: r for r in summary}}
    work = fin = 0.0
    per_stage = {r["stage"]: 0.0 for r in summary}
    basis = {}
    for name, n in corpus.items():
        d = datasets.get(name)
        basis[name] = "measured" if d else "pooled"
        d = d or pooled
        work += d["work_ms_per_frame"] / 1000 * n
        fin += d["finalize_ms_per_frame"] / 1000 * n
        for k in per_stage:
            per_stage[k] += (d["stages"].get(k) or pooled["stages"][k])["kib_per_frame"] * 1024 * n
    return {
        "frames": sum(corpus.values()), "cores_per_machine": cores, "basis": basis,
        "hours": {m: {"partitions_h": work / (m * cores) / 3600, "finalize_h": fin / 3600,
                      "total_h": (work / (m * cores) + fin) / 3600} for m in machines},
        "bytes": sum(per_stage.values()),
        "per_stage_bytes": per_stage,
    }


def format_md(summary: list[dict], ex: dict, meta: dict, datasets: dict[str, dict] | None = None) -> str:
    ns = sorted(next(iter(summary))["wall_ms_per_frame"]) if summary else []
    top = ns[-1] if ns else 1
    lines = [f"Measured on {meta['cpu']} ({meta['executor']} executor), {meta['measured_frames']} frames of "
             f"{meta['manifest']}, device {meta['device']}; work per frame at {top} worker(s).", "",
             "| stage | frames | partitions | work ms/frame | driver ms/frame (serial: finalize + manifest) | "
             + " | ".join(f"wall ms/frame, {n} worker{'s' if n > 1 else ''}" for n in ns)
             + f" | efficiency at {top} | KiB/frame |",
             "|---" * (6 + len(ns)) + "|"]
    for r in summary:
        eff = "–" if r["efficiency"] is None else f"{r['efficiency']:.2f}"
        lines.append(f"| {r['stage']} | {r['frames']} | {r['partitions']} | {r['work_ms_per_frame']:.1f} | "
                     f"{r['finalize_ms_per_frame']:.1f} | "
                     + " | ".join(f"{r['wall_ms_per_frame'][n]:.1f}" for n in ns)
                     + f" | {eff} | {r['kib_per_frame']:.0f} |")
    cams = [r["stage"] for r in summary if r["stage"].startswith("render")]
    if datasets:
        lines += ["", f"Per dataset, every stage and camera, at {top} worker(s):", "",
                  "| dataset | frames measured | work ms/frame | driver ms/frame | corpus frames |", "|---|---|---|---|---|"]
        for name, d in datasets.items():
            lines.append(f"| {name} | {d['frames']} | {d['work_ms_per_frame']:.1f} | {d['finalize_ms_per_frame']:.1f} | "
                         f"{meta['corpus'].get(name, 0):,} |")
    basis = ex.get("basis") or {}
    pooled = [k for k, b in basis.items() if b == "pooled"]
    how = ("each dataset at its own measured cost per frame" if not pooled else
           f"each dataset at its own measured cost per frame, {', '.join(pooled)} (not measured) at the measured mean")
    lines += ["", f"Extrapolated to {ex['frames']:,} frames ({', '.join(f'{k} {v:,}' for k, v in meta['corpus'].items())})"
              f" x {len(cams)} camera(s), {ex['cores_per_machine']} cores per machine, {how}:", "",
              "| machines | partitions (h) | driver, serial (h) | total (h) | serial share | parallel efficiency |",
              "|---|---|---|---|---|---|"]
    one = ex["hours"].get(1, ex["hours"].get("1"))
    for m, h in ex["hours"].items():
        eff = f"{one['total_h'] / (int(m) * h['total_h']):.2f}" if one and h["total_h"] else "–"
        share = f"{h['finalize_h'] / h['total_h']:.2f}" if h["total_h"] else "–"
        lines.append(f"| {m} | {h['partitions_h']:.2f} | {h['finalize_h']:.2f} | {h['total_h']:.2f} | {share} | {eff} |")
    lines += ["", f"Stores: {ex['bytes'] / 1e9:.0f} GB in all ("
              + ", ".join(f"{k} {v / 1e9:.0f} GB" for k, v in ex["per_stage_bytes"].items()) + ")."]
    return "\n".join(lines) + "\n"


@click.command("scale")
@click.argument("run_manifest", type=click.Path(dir_okay=False, exists=True))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Folder of the measurement: workers-N/ per worker count, scale.json, scale.md.")
@click.option("--workers", "workers", type=click.IntRange(min=1), multiple=True, default=(1, 2), show_default=True,
              help="Worker counts to measure (repeatable).")
@click.option("--executor", type=click.Choice(["process", "ray"]), default="process", show_default=True,
              help="Where partitions run (a local Ray per worker count, or the cluster of --address).")
@click.option("--address", default=None, help="With --executor ray: the cluster to join, 'auto' or HOST:PORT.")
@click.option("--local-cluster", is_flag=True,
              help="With --executor ray: each worker count N on a fresh cluster of N separate `ray start` nodes "
                   "of one CPU on this machine, joined by address (pipeline/ray_cluster.py), not one local Ray.")
@click.option("--partition-frames", type=click.IntRange(min=1), default=None,
              help="Frames per partition of depth, clouds and render (default: their zarr shard size) and of a "
                   "long ingest source (default 1024).")
@click.option("--device", default="cpu", show_default=True, help="Where depth inference and rendering run.")
@click.option("--frames", "corpus", multiple=True, metavar="NAME=N",
              help="The corpus to extrapolate to, frames per dataset (repeatable; default: recon=430000 "
                   "gs=200000 kitti=23200).")
@click.option("--machines", type=click.IntRange(min=1), multiple=True, default=(1, 8), show_default=True,
              help="Machine counts of the extrapolation (repeatable).")
@handle_errors
def scale_cmd(run_manifest, out, workers, executor, address, local_cluster, partition_frames, device, corpus,
              machines):
    """Measure the data stages of RUN_MANIFEST per worker count and extrapolate to a RECON-size run."""
    if address and executor != "ray":
        raise click.UsageError("--address is the Ray cluster to join: it needs --executor ray")
    if local_cluster and (executor != "ray" or address):
        raise click.UsageError("--local-cluster starts its own Ray nodes: it needs --executor ray and no --address")
    frames = dict(DEFAULT_FRAMES)
    if corpus:
        frames = {}
        for c in corpus:
            name, _, n = c.partition("=")
            if not n.isdigit():
                raise click.UsageError(f"--frames expects NAME=N (frames of dataset NAME), got {c!r}")
            frames[name] = int(n)
    out = Path(out)
    runs, t0 = {}, time.perf_counter()
    for n in sorted(set(workers)):
        click.echo(f"-- {n} worker(s): {out / f'workers-{n}'}")
        if local_cluster:
            import ray  # lazy: loads ray

            with LocalCluster(nodes=n, cpus=1) as cluster:
                click.echo(f"   {n} ray node(s) at {cluster.address}")
                try:
                    runs[n] = measure(Path(run_manifest), out / f"workers-{n}", n, executor, cluster.address,
                                      partition_frames, device)
                finally:
                    ray.shutdown()  # this driver's connection, before its cluster stops
        else:
            runs[n] = measure(Path(run_manifest), out / f"workers-{n}", n, executor, address, partition_frames,
                              device)
    summary = summarise(runs)
    cores = os.cpu_count() or 1
    datasets = per_dataset(runs[max(runs)])
    ex = extrapolate(summary, frames, sorted(set(machines)), cores, datasets)
    meta = {"cpu": cpu_name(), "executor": executor + (" (local cluster: N nodes of 1 CPU)" if local_cluster else ""),
            "device": device, "manifest": str(run_manifest),
            "measured_frames": max((r["frames"] for r in summary if r["stage"] == "ingest"), default=0),
            "corpus": frames, "wall_s": round(time.perf_counter() - t0, 1)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "scale.json").write_text(json.dumps({"meta": meta, "runs": runs, "summary": summary,
                                                "datasets": datasets, "extrapolation": ex}, indent=1) + "\n")
    md = format_md(summary, ex, meta, datasets)
    (out / "scale.md").write_text(md)
    click.echo("\n" + md)
    click.echo(f"wrote {out / 'scale.md'} and scale.json")
