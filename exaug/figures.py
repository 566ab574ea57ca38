"""docs/figures.md from bench.json: the measured figures of ``make bench``, as a generated file.

    python -m exaug.figures bench.json --out docs/figures.md

``make bench`` runs it after ``python -m exaug.bench``.  The file names the machine that measured
(CPU model, instruction sets, cores, torch) and the load average before and after the run, because
figures measured beside other jobs come out several times lower.  It holds the headline figures
(with the targets the project set), then every figure of bench.json by part, then the tables the
parts returned (view synthesis against truth, depth quality), and what was skipped or failed.
Nothing here measures anything: a figure that is not in bench.json is "not measured in this run".
"""

from __future__ import annotations

import json
import math
import platform
import re
import sys
from pathlib import Path

import click

#: (bench.json key, or a regular expression with one group, what it measures, unit, target).  A
#: pattern gives one row per matching key, its group (a camera, a dataset) shown after the label.
_CAM = r"([a-z0-9_]+?)"
HEADLINE: list[tuple[str, str, str, str]] = [
    ("machine.sgemm_gflops", "this machine: float32 2048^2 sgemm, torch's threads", "GFLOP/s", ""),
    ("machine.memory_gbps", "this machine: memory copy, one thread (read + written)", "GB/s", ""),
    (r"synth\.synth_([a-z]+)_rays_per_cpu_s", "synth ray casting (open3d, CPU)", "rays per CPU s", ""),
    (r"synth\.synth_([a-z]+)_frame_cpu_s", "synth, one textured frame", "CPU s", ""),
    ("ingest.ingest_recon_stage_fps_2w", "ingest RECON 640x480 JPEG -> 416x128, 2 workers", "frames/s", ">= 200"),
    ("ingest.ingest_recon_stage_fps_1w", "ingest RECON, 1 worker", "frames/s", ""),
    ("ingest.ingest_gs_stage_fps_2w", "ingest GS raw 1280x720 JPEG, 2 workers", "frames/s", ""),
    ("ingest.ingest_kitti_stage_fps_2w", "ingest KITTI 1241x376 PNG, 2 workers", "frames/s", ""),
    (r"ingest_damage\.ingest_damage_([a-z0-9]+)_caught", "JPEG damage caught by strict decode", "share", ""),
    (r"depth\.depth_infer_fps(.*)", "depth inference 416x128, batch 16", "frames/s", ">= 20"),
    ("depth.depth_stage_vs_network", "depth stage's partition against its network alone, a worker's threads",
     "ratio", ">= 0.5"),
    ("depth.depth_infer_vs_sgemm", "depth network's GFLOP/s against a same-round sgemm", "ratio", ">= 0.5"),
    ("depth.depth_train_fps", "depth training, the demo preset", "frames/s", ""),
    ("splat.splat_paper_kernel_fps", "splat, paper algorithm, 416x128 -> 128x128, hole filling", "frames/s",
     ">= 800"),
    ("splat.splat_paper_kernel_1thread_fps", "the same on 1 thread", "frames/s", ""),
    ("splat.splat_nearest_kernel_fps", "splat, nearest z-buffer", "frames/s", ""),
    ("splat.splat_paper_torch_fps", "splat, paper algorithm in torch (no C compiler)", "frames/s", ""),
    (rf"viewsynth\.render_{_CAM}_fps", "render stage on a 256-frame partition, 1 thread", "frames/s", ""),
    (rf"viewsynth\.render_{_CAM}_vs_kernel", "render stage against the splat kernel alone", "ratio", ">= 0.5"),
    (rf"viewsynth\.render_{_CAM}_torch_fps", "the same synthesis in torch (no C compiler)", "frames/s", ""),
    (r"render\.shard_(.+)_image_bytes_per_frame", "shard bytes per frame, images + masks", "bytes", ""),
    (r"render\.shard_(.+)_cloud_bytes_per_frame", "shard bytes per frame, J_geo clouds", "bytes", ""),
    (r"render\.shard_(.+)_random_read_fps", "shard random access (image + mask + cloud)", "frames/s", ""),
    (r"render\.shard_(.+)_lens_coverage", "shard coverage: its renders' share of the camera's lens pixels", "share", ""),
    ("trainer.reader_samples_per_s", "trainer reader (its own shard-file reader)", "samples/s", ">= 500"),
    ("trainer.reader_cached_samples_per_s", "trainer reader, images cached", "samples/s", ""),
    ("trainer.train_steps_per_s", "policy training", "steps/s", ""),
    ("navigate.closed_loop_steps_per_s", "closed loop: render + policy + navigator + simulator", "steps/s", ""),
    ("navigate.replay_trial_s", "one replay trial (without rendering)", "s", ""),
    (r"reproducibility\.depth_f16_differ_(.+)", "depth values differing from the unset capability", "share of values", ""),
    (r"reproducibility\.render_identical_(.+)", "renders byte-identical to the unset capability", "1 = yes", ""),
]
#: Instruction sets worth naming: they change the speed of torch's kernels and of the render kernel.
FLAGS = ("avx2", "avx512f", "amx_tile")


def cpu_model() -> tuple[str, list[str]]:
    """The CPU's model name and which of FLAGS it has (Linux /proc/cpuinfo; else platform's)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine() or "unknown", []
    model, flags = "", set[str]()
    for line in text.splitlines():
        key, _, val = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = val.strip()
        elif key == "flags" and not flags:
            flags = set(val.split())
    return model or platform.machine() or "unknown", [f for f in FLAGS if f in flags]


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        if v == 0 or abs(v) >= 100:
            return f"{v:,.0f}"
        return f"{v:.3g}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def _flags(flags) -> str:
    if flags is None:
        return "not recorded"
    return ", ".join(flags) if flags else "none of " + ", ".join(FLAGS)


def _busy(m: dict) -> list[str]:
    """A warning when the machine was shared: a 1-minute load above half its cores, before or after."""
    cpus = m.get("cpus") or 0
    loads = [v[0] for v in (m.get("load_average_start"), m.get("load_average_end")) if v]
    if not cpus or not loads or max(loads) <= cpus / 2:
        return []
    return [f"**This run shared the machine** (1-minute load up to {max(loads):.1f} on {cpus} cores): its figures",
            "are lower than a quiet machine's, by 2-10x. A quiet run's figures are in",
            "[evidence.md](evidence.md#make-bench-on-a-quiet-machine-2026-12-16).", ""]


def _load(v) -> str:
    if not v:
        return "not recorded"
    return " / ".join(f"{x:.2f}" for x in v) + " (1 / 5 / 15 min)"


def _headline(figures: dict) -> list[str]:
    rows = []
    for pattern, what, unit, target in HEADLINE:
        if pattern in figures:
            matches = [(pattern, what)]
        else:
            rx = re.compile(pattern)
            matches = [(k, f"{what}: {m.group(1).strip('_')}" if m.group(1).strip("_") else what)
                       for k in sorted(figures) if (m := rx.fullmatch(k)) and not isinstance(figures[k], str)]
            # a stage figure's pattern must not take the kernel's, the synthesis' or torch's keys
            matches = [(k, label) for k, label in matches
                       if not re.search(r"_(kernel|synth|torch)_fps$", k) or re.search(r"_(kernel|synth|torch)_fps", pattern)]
        if not matches:
            rows.append(f"| {what} | not measured in this run | {unit} | {target or '–'} | – |")
        rows += [f"| {label} | {_fmt(figures[k])} | {unit} | {target or '–'} | `{k}` |" for k, label in matches]
    return ["| what | figure | unit | target | bench.json key |", "|---|---|---|---|---|", *rows]


def render(bench: dict, source: str = "bench.json") -> str:
    """The markdown of docs/figures.md for one bench.json (a dict as ``exaug.bench`` writes it)."""
    m = bench.get("machine", {})
    figures = bench.get("figures", {})
    tables = bench.get("tables", {})
    errors = bench.get("errors", {})
    skipped = {k: v for k, v in figures.items() if isinstance(v, str) and k.endswith("_skipped")}
    lines = [
        "# Measured figures",
        "",
        f"Generated by `make bench` (`python -m exaug.figures {source}`) from `{source}`: do not edit by hand;",
        "run `make bench` to measure again. Compare figures only between runs on a quiet machine of the same",
        "kind: measured beside other jobs they come out 2-10x lower.",
        "",
        *_busy(m),
        "| machine | |",
        "|---|---|",
        f"| CPU | {m.get('cpu') or 'not recorded'} |",
        f"| instruction sets | {_flags(m.get('cpu_flags'))} |",
        f"| cores | {m.get('cpus', 'not recorded')} |",
        f"| load average before | {_load(m.get('load_average_start'))} |",
        f"| load average after | {_load(m.get('load_average_end'))} |",
        f"| CUDA | {m.get('cuda', 'not recorded')} |",
        f"| python, torch | {m.get('python', '?')}, {m.get('torch', '?')} |",
        f"| platform | {m.get('platform', 'not recorded')} |",
        f"| commit | {m.get('commit') or 'not recorded'} |",
        f"| started (UTC) | {m.get('started') or 'not recorded'} |",
        f"| wall time | {_fmt(m['wall_s']) + ' s' if 'wall_s' in m else 'not recorded'} |",
        "",
        "## Headline figures",
        "",
        *_headline(figures),
        "",
    ]
    if skipped or errors:
        lines += ["## Skipped and failed parts", ""]
        lines += [f"- `{k}`: skipped, {_fmt(v)}" for k, v in sorted(skipped.items())]
        lines += [f"- `{k}`: **failed**, {_fmt(v)}" for k, v in sorted(errors.items())]
        lines += ["", "The shard, view-synthesis and depth-quality parts need a finished `make demo` (`out/demo`).", ""]
    lines += ["## Every figure, by part", ""]
    parts: dict[str, list[str]] = {}
    for k in sorted(figures):
        part, _, name = k.partition(".")
        parts.setdefault(part, []).append(f"| `{name}` | {_fmt(figures[k])} |")
    for part, rows in parts.items():
        lines += [f"### {part}", "", "| figure | value |", "|---|---|", *rows, ""]
    if tables:
        lines += ["## Tables", ""]
        for name in sorted(tables):
            lines += [f"### {name}", "", str(tables[name]).strip(), ""]
    return "\n".join(lines).rstrip() + "\n"


@click.command()
@click.argument("bench_json", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", default="docs/figures.md", show_default=True, help="The markdown file to write.")
def main(bench_json, out):
    """Write OUT (docs/figures.md) from BENCH_JSON, the file `python -m exaug.bench` writes."""
    try:
        bench = json.loads(Path(bench_json).read_text())
    except (OSError, ValueError) as e:
        click.echo(f"{bench_json}: not a bench.json ({e})", err=True)
        sys.exit(1)
    if not isinstance(bench, dict) or not isinstance(bench.get("figures", {}), dict):
        click.echo(f"{bench_json}: not a bench.json (no figures object)", err=True)
        sys.exit(1)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(render(bench, Path(bench_json).name))
    click.echo(f"wrote {out}")


if __name__ == "__main__":
    main()
