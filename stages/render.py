"""The ``render`` stage and ``exaug render``: target-camera training shards.

For each source frame: its depth (``exaug.depth/1``) and image (``exaug.episodes/1``)
are back-projected into a coloured robot-frame cloud (``pipeline.backproject``),
moved into the target camera's optical frame (both cameras on the same robot at
the same pose: mount to mount), projected with the target model and splatted
(``pipeline.splat``, the paper's four-corner merge + hole fill by default).
Source pixels whose ray hit nothing (NaN depth inside the lens: the sky of
ground-truth depth) are splatted at ``backproject.SKY_DEPTH``, behind everything,
unless ``sky: false``; without it the hole fill smears foreground into the sky.  A
``dual_fisheye`` target renders each lens separately into its half of the image.
Points are ordered by range (distance to the target's optical centre), which
is the z-buffer order along a ray and stays defined beyond 90 deg of incidence.
On the CPU the whole chain runs as one compiled pass per frame (``viewsynth.synthesize``,
``splat_kernel.synth_cpu``: the definition of the rendered bytes); torch does the same maths on
CUDA and without a C compiler, within a tolerance.  The partition's work is
``viewsynth.render_range``.

The output is the self-contained shard store described in
:class:`exaug.pipeline.stores.ShardStore`: target images and masks, copies of
time / pose / vel / cmd / collision / source_frame / episode and the episode
index, the J_geo clouds copied from the clouds store, and attributes.  Depth and
clouds are inputs, never recomputed here: a new camera only renders.

Partitions are frame ranges of ``block_frames`` frames (= frames per zarr shard of the
image arrays) or of ``--partition-frames``; finalize appends them in frame order and
writes every shard whole from one writer, so the bytes do not depend on the partition size.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import click
import numpy as np

from exaug.pipeline import splat_kernel
from exaug.pipeline.cliutil import handle_errors, on_error_option, overwrite_option, workers_option
from exaug.pipeline.depth_inputs import (
    BACKPROJECT_PARAMS,
    depth_scale,
    frame_partitions,
    open_inputs,
    partition_range,
)
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.manifests import Field
from exaug.pipeline.runner import Input, PartResult, Stage, format_skips, run_stage, summary_table
from exaug.pipeline.schemas import SERIES
from exaug.pipeline.stores import SHARD_SCHEMA, CloudStore, PartShards, StoreWriter
from exaug.pipeline.viewsynth import offpath_offsets, render_range, target_lenses

#: Params of the render stage (``params.render`` of a run manifest): view synthesis, and the
#: back-projection params it shares with the clouds stage (the plan routes those to both, and
#: the J_geo cloud keys of ``params.render`` to the clouds stage only).
RENDER_PARAMS: dict[str, Field] = {
    "method": Field("choice", default="paper", choices=("paper", "nearest")),
    # hole fill (pipeline.splat.fill_holes): reach in px, and how many directions must agree
    "max_fill_distance": Field("int", default=8),
    "fill_min_neighbours": Field("int", default=2),
    # the paper variant's see-through test (pipeline.splat step 2b); radius 0 = off
    "visibility_radius": Field("int", default=3, check=lambda x: None if x >= 0 else "an integer >= 0"),
    "visibility_tol": Field("float", default=0.2, check=lambda x: None if x >= 0 else "a number >= 0"),
    # rays that hit nothing (NaN depth inside the lens: the sky of ground-truth depth)
    # are splatted at backproject.SKY_DEPTH behind everything
    "sky": Field("bool", default=True),
    # frames back-projected and splatted per torch call (memory vs per-call overhead)
    "batch": Field("int", default=16, check=lambda x: None if x > 0 else "a positive integer"),
    **BACKPROJECT_PARAMS,
}


# ----------------------------------------------------------------------------
# The stage


class RenderStage(Stage):
    """episodes + depth + clouds x target camera -> exaug.shard/1.

    config: {"camera": target camera dict (validate_camera), "camera_name": str}.  ``camera``
    None renders the dataset's *source* camera at its own mount (the "raw images" of the
    paper's ablations: geometry, clouds and store layout identical to every other shard).
    Sources with one camera per episode (KITTI sequences of different calibrations) use
    the first episode's camera for the whole shard.

    ``config["offpath"]`` = {lateral m, yaw rad, seed} (beyond the paper; absent: off): every frame
    is also rendered from a robot offset by (0, dy, dyaw) in its recorded robot frame, dy and dyaw
    uniform within +-lateral and +-yaw, drawn from (seed, frame) (``viewsynth.offpath_offsets``):
    ``data/offpath_image``, ``data/offpath_valid`` and ``data/offpath`` (N, 3) [0, dy, dyaw], the
    offset of each frame's off-path view.  The trainer's ``offpath`` setting uses them.
    """

    name = "render"
    version = "4"  # 4: the render kernel defines the bytes (rays and projection: every model, every CPU)
    PARAMS = RENDER_PARAMS

    def __init__(self, out, inputs=None, params=None, config=None, label=None, device: str = "cpu"):
        super().__init__(out, inputs, params, config, label)
        # Where back-projection, projection and splat run.  Not fingerprinted, like the depth
        # stage's device: a CUDA render is the same shard (the splat is the same bits; the float64
        # projection may round differently in the last bits).
        self.device = str(device)

    def to_device(self, device: str) -> "RenderStage":
        """Render on ``device`` (``exaug run --device``)."""
        self.device = str(device)
        return self

    def _camera(self):
        from exaug.pipeline.cameras import Camera

        return Camera.from_manifest(self._camera_dict())

    def _camera_dict(self) -> dict:
        cam = self.config.get("camera")
        if cam:
            return cam
        es, ds = open_inputs(self)
        return ds.backprojection_camera(es, 0).to_manifest()

    def partitions(self) -> list[str]:
        from exaug.pipeline.stores import EpisodeStore

        n = EpisodeStore(self.inputs["episodes"].path).n_frames
        return frame_partitions(self, n, self.params["block_frames"])

    def process(self, key: str, work: Path) -> PartResult:
        es, ds = open_inputs(self)
        scale = depth_scale(self, ds)
        target = self._camera()
        a, b = partition_range(key)
        p = self.params
        images, valid = render_range(es, ds, a, b, scale, target, target_lenses(target), method=p["method"],
                                     max_fill_distance=p["max_fill_distance"],
                                     fill_min_neighbours=p["fill_min_neighbours"],
                                     visibility_radius=p["visibility_radius"], visibility_tol=p["visibility_tol"],
                                     sky=p["sky"], rel_jump=p["flying_rel_jump"], ratio=p["flying_ratio"],
                                     batch=p["batch"], device=self.device)
        extra = {}
        off = self.config.get("offpath")
        if off:
            offsets = offpath_offsets(range(a, b), off["lateral"], off["yaw"], off.get("seed", 0))
            oi, ov = render_range(es, ds, a, b, scale, target, target_lenses(target), method=p["method"],
                                  max_fill_distance=p["max_fill_distance"], fill_min_neighbours=p["fill_min_neighbours"],
                                  visibility_radius=p["visibility_radius"], visibility_tol=p["visibility_tol"],
                                  sky=p["sky"], rel_jump=p["flying_rel_jump"], ratio=p["flying_ratio"],
                                  batch=p["batch"], device=self.device, offsets=offsets)
            extra = {"offpath_image": oi, "offpath_valid": ov, "offpath": offsets}
        save_render_part(work, a, b, es.n_frames, p["block_frames"], image=images, valid=valid, **extra)
        kernel = self.device == "cpu" and splat_kernel.available()
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a},
                          extra={"valid_fraction": float(valid.mean()) if valid.size else 0.0,
                                 "render_backend": "kernel" if kernel else "torch",
                                 "render_build": splat_kernel.backend_name() if kernel else "torch"})

    def finalize(self, results, parts, final: Path) -> dict:
        es, ds = open_inputs(self)
        if "clouds" not in self.inputs:
            raise StageError(f"{self.label}: missing input 'clouds' (the clouds store of this depth store)")
        cs = CloudStore(self.inputs["clouds"].path)
        N = es.n_frames
        if cs.n_frames != N or len(cs.offsets) != N + 1:
            raise StoreError(f"{cs.path}: clouds store has {cs.n_frames} frames, the episode store {es.path} {N}")
        target = self._camera()
        attrs = shard_attrs(self, es, ds, cs, self._camera_dict(), self.config.get("camera_name"),
                            {"method": self.params["method"],
                             **({"offpath": dict(self.config["offpath"])} if self.config.get("offpath") else {})})
        # which path rendered the partitions: "kernel" (the definition of the bytes, whichever build
        # variant: they give the same bytes; the report names it) or "torch" (within tolerance)
        attrs["provenance"]["render_backend"] = sorted({r.extra.get("render_backend", "torch")
                                                        for r in results.values()})
        write_shard(final, attrs, es, cs, (target.height, target.width), self.params["block_frames"],
                    (parts[k] / "render.npz" for k in parts))
        vf = [r.extra.get("valid_fraction", 0.0) * r.counts.get("frames_out", 0) for r in results.values()]
        return {"valid_fraction": (sum(vf) / N) if N else 0.0, "cloud_points": int(cs.offsets[-1])}


# ----------------------------------------------------------------------------
# Shard assembly (shared with the truth-render stage, stages/truth_views.py)


def shard_attrs(stage: Stage, es, ds, cs, camera: dict, camera_name: str | None, extra: dict) -> dict:
    """The attributes of an ``exaug.shard/1`` store written by ``stage`` from episode store ``es``,
    depth store ``ds`` and clouds store ``cs`` for target ``camera``; ``extra`` adds or overrides keys
    (the render stage's splatting ``method``, the truth-render stage's ``views``)."""
    truth = es.attrs.get("truth")
    if truth:
        truth = os.path.relpath((es.path.parent / truth).resolve(), stage.out.parent.resolve())
    attrs = {
        "camera": camera,
        "camera_name": camera_name or camera.get("name"),
        "dataset": es.attrs.get("dataset"), "format": es.attrs.get("format"), "rate": es.attrs.get("rate"),
        "robot": es.attrs.get("robot"), "pair_window": es.attrs.get("pair_window"),
        "source_camera": ds.attrs.get("camera") or es.attrs.get("camera"),
        "depth_estimator": ds.attrs.get("estimator"), "depth_metric": bool(ds.attrs.get("metric", False)),
        "depth_scale": depth_scale(stage, ds), "scale_source": ds.attrs.get("scale_source"),
        "height_band": cs.attrs.get("height_band"), "cloud_radius": cs.attrs.get("cloud_radius"),
        "cloud_reach": cs.attrs.get("cloud_reach"),
        "truth": truth, "episodes": es.attrs.get("episodes"),
        # where the inputs were, relative to the shard's folder (for `exaug inspect`)
        "inputs": {k: os.path.relpath(Path(v.path).resolve(), stage.out.parent.resolve())
                   for k, v in stage.inputs.items()},
        "fingerprint": stage.fingerprint(),
        "fingerprints": {"shard": stage.fingerprint(), **{k: v.fingerprint() for k, v in stage.inputs.items()}},
        "provenance": {"stage": stage.name, "version": stage.version, "params": stage.params},
        **extra,
    }
    return json.loads(json.dumps(attrs, default=str))


#: The per-frame image arrays of a shard store (the off-path pair only with ``attrs["offpath"]``).
SHARD_IMAGE_ARRAYS = ("image", "valid", "offpath_image", "offpath_valid")


def save_render_part(work: Path, a: int, b: int, n: int, block_frames: int, **arrays) -> None:
    """A render partition's output, ``work/render.npz``: of each of :data:`SHARD_IMAGE_ARRAYS` in
    ``arrays`` (frames [a, b) of an n-frame store), the zarr shards that lie wholly inside [a, b)
    encoded here (:class:`~exaug.pipeline.stores.PartShards`, what :func:`write_shard` would write
    from the same rows) and the rows of the others; any other array (``offpath``) whole."""
    ps = PartShards(work, a, b, n)
    left = {k: ps.encode(f"data/{k}", v, shard_frames=block_frames) if k in SHARD_IMAGE_ARRAYS else v
            for k, v in arrays.items()}
    np.savez(work / "render.npz", **left)
    ps.close()


def write_shard(final: Path, attrs: dict, es, cs, hw: tuple[int, int], block_frames: int, parts) -> None:
    """Write an ``exaug.shard/1`` store at ``final``: images and masks from ``parts`` (npz files with
    ``image`` (n, h, w, 3) uint8 and ``valid`` (n, h, w) bool, in frame order, together the N frames of
    ``es``), the per-frame series and episode index of ``es``, the J_geo clouds of ``cs``, ``attrs``.
    With ``attrs["offpath"]`` the parts also hold ``offpath_image``, ``offpath_valid`` and ``offpath``
    (the off-path views and their offsets, see :class:`RenderStage`).  The shards a part encoded
    itself (:func:`save_render_part`) are linked into place, and the clouds are copied file for file
    from ``cs`` (the same arrays): what this process encodes is the partly covered shards and the
    small per-frame series."""
    N = es.n_frames
    wr = StoreWriter(final, SHARD_SCHEMA, attrs=attrs)
    h, w = hw
    img = wr.appender("data/image", (N, h, w, 3), np.uint8, per_frame=True, shard_frames=block_frames)
    val = wr.appender("data/valid", (N, h, w), bool, per_frame=True, shard_frames=block_frames)
    offpath = bool(attrs.get("offpath"))
    if offpath:
        oimg = wr.appender("data/offpath_image", (N, h, w, 3), np.uint8, per_frame=True, shard_frames=block_frames)
        oval = wr.appender("data/offpath_valid", (N, h, w), bool, per_frame=True, shard_frames=block_frames)
        offs = []
    for f in parts:
        folder = Path(f).parent
        with np.load(f) as z:
            img.append_part(folder, z["image"])
            val.append_part(folder, z["valid"])
            if offpath:
                oimg.append_part(folder, z["offpath_image"])
                oval.append_part(folder, z["offpath_valid"])
                offs.append(z["offpath"])
    if offpath:
        wr.write("data/offpath", np.concatenate(offs) if offs else np.zeros((0, 3)))
    for key, (dt, _shape) in SERIES.items():
        if key in es.data:
            wr.write(f"data/{key}", np.asarray(es.data[key][:], dtype=dt))
        elif key == "cmd":
            wr.write("data/cmd", np.full((N, 2), np.nan))
        else:
            raise StoreError(f"{es.path}: missing data/{key}")
    wr.write("data/episode", es.episode_of(np.arange(N)).astype(np.int64))
    wr.write("meta/episode_ends", es.episode_ends)
    P = int(cs.offsets[-1])
    if not wr.copy_ragged(P, cs):  # the clouds store's files where its arrays have the shard's layout
        step = 1 << 20
        wr_src = ({"points": cs.clouds["points"][i:min(P, i + step)],
                   "weights": cs.clouds["weights"][i:min(P, i + step)]} for i in range(0, P, step))
        wr.write_ragged(P, wr_src)
    wr.write("clouds/offsets", cs.offsets)
    wr.close()


# ----------------------------------------------------------------------------
# CLI


@click.command("render")
@click.option("--episodes", "episodes", required=True, type=click.Path(file_okay=False),
              help="Episode store (exaug.episodes/1).")
@click.option("--depth", "depth", required=True, type=click.Path(file_okay=False),
              help="Depth store (exaug.depth/1) of those episodes.")
@click.option("--camera", "camera", required=True, type=click.Path(dir_okay=False),
              help="Target camera manifest (YAML).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Shard store to write.")
@click.option("--clouds", "clouds", type=click.Path(file_okay=False),
              help="Clouds store (exaug.clouds/1); default: computed (once) into OUT's folder _clouds/.")
@click.option("--method", type=click.Choice(["paper", "nearest"]), default="paper", show_default=True,
              help="Splatting: the paper's four-corner merge, or a nearest z-buffer.")
@click.option("--depth-scale", type=float, help="Metres per depth unit, for a non-metric depth store.")
@click.option("--device", default="cpu", show_default=True,
              help="Where view synthesis runs: cpu, cuda, cuda:N (not the CPU's bytes to the last bit).")
@workers_option
@on_error_option
@overwrite_option
@handle_errors
def render_cmd(episodes, depth, camera, out, clouds, method, depth_scale, device, workers, on_error, overwrite):
    """Render a target camera's training shards from cached depth (depth is never recomputed)."""
    from exaug.pipeline.executors import make_executor
    from exaug.pipeline.manifests import load_camera
    from exaug.stages.clouds import CloudStage  # the CLI composes the two stages, as exaug run does

    cam = load_camera(camera)
    shared = {} if depth_scale is None else {"depth_scale": depth_scale}
    params = {"method": method, **shared}
    out = Path(out)
    inputs = {"episodes": Input(Path(episodes)), "depth": Input(Path(depth))}
    executor = make_executor(workers)
    outcomes = []
    if clouds is None:
        dpath = Path(depth)
        cstage = CloudStage(out.parent / "_clouds" / f"{dpath.parent.name}-{dpath.stem}.zarr", inputs=dict(inputs),
                            params=shared, label=f"clouds:{dpath.stem}")
        outcomes.append(run_stage(cstage, executor, on_error=on_error))
        inputs["clouds"] = Input(cstage.out, producer=cstage)
    else:
        inputs["clouds"] = Input(Path(clouds))
    stage = RenderStage(out, inputs=inputs, params=params, config={"camera": cam, "camera_name": cam["name"]},
                        label=f"render:{cam['name']}", device=device)
    outcomes.append(run_stage(stage, executor, on_error=on_error, overwrite=overwrite))
    click.echo(summary_table(outcomes))
    skips = format_skips(outcomes)
    if skips:
        click.echo(skips)
    click.echo(f"shards: {out}")


# ----------------------------------------------------------------------------
# Benchmarks (called by `make bench` through exaug.bench)


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in Path(p).rglob("*") if f.is_file()) if Path(p).exists() else 0


def shard_figures(path, reads: int = 200, seed: int = 0) -> dict:
    """Bytes per frame of a shard store (images + masks, clouds) and its random-access
    read rate (frames/s: one image, mask and J_geo cloud per read, fresh store handle)."""
    from exaug.pipeline.stores import ShardStore

    path = Path(path)
    sh = ShardStore(path)
    n = max(1, sh.n_frames)
    out = {"frames": sh.n_frames,
           "image_bytes_per_frame": (_dir_bytes(path / "data" / "image") + _dir_bytes(path / "data" / "valid")) / n,
           "cloud_bytes_per_frame": _dir_bytes(path / "clouds") / n,
           "cloud_points_per_frame": float(sh.cloud_offsets[-1]) / n}
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, sh.n_frames, reads)
    sh = ShardStore(path)
    t0 = time.perf_counter()
    for i in idx:
        sh.image(i)
        sh.valid(i)
        sh.cloud(i)
    out["random_read_fps"] = reads / (time.perf_counter() - t0)
    return out


def bench(run_out: str | Path = "out/demo") -> dict:
    """Per shard of a finished run: bytes per frame (images vs clouds) and random-access read rate.
    (The per-frame synthesis rate is pipeline.viewsynth.bench; the fidelity table stages.fidelity.bench.)"""
    out = {}
    shards = sorted(p for p in (Path(run_out) / "shards").glob("*/*.zarr") if (p / "_stage.json").is_file())
    for p in shards:
        f = shard_figures(p)
        key = f"shard_{p.parent.name}_{p.stem}"
        for k in ("image_bytes_per_frame", "cloud_bytes_per_frame", "random_read_fps"):
            out[f"{key}_{k}"] = f[k]
    if not shards:
        out["shards_skipped"] = f"no finished shards under {run_out}/shards"
    return out


__all__ = ["RenderStage", "render_cmd", "bench", "save_render_part", "shard_attrs", "shard_figures", "write_shard"]
