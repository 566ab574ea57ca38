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

import time
from pathlib import Path

import numpy as np

from exaug.pipeline import splat_kernel
from exaug.pipeline.cameras import Camera
from exaug.pipeline.depth_inputs import (
    BACKPROJECT_PARAMS,
    depth_scale,
    drop_unset,
    frame_partitions,
    open_inputs,
)
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.layout import SHARDS_DIR
from exaug.pipeline.manifests import Field
from exaug.pipeline.render_defaults import (
    FILL_MIN_NEIGHBOURS,
    MAX_FILL_DISTANCE,
    VISIBILITY_RADIUS,
    VISIBILITY_TOL,
)
from exaug.pipeline.runner import PartResult, Stage, partition_range
from exaug.pipeline.shard_writer import save_render_part, shard_attrs, write_shard
from exaug.pipeline.stores import CLOUD_POINTS, CloudStore, EpisodeStore, ShardStore
from exaug.pipeline.viewsynth import (
    APPROACH_CONE,
    APPROACH_GAP,
    APPROACH_REACH,
    approach_offsets,
    offpath_offsets,
    render_range,
    target_lenses,
)

#: Params of the render stage (``params.render`` of a run manifest): view synthesis, and the
#: back-projection params it shares with the clouds stage (the plan routes those to both, and
#: the J_geo cloud keys of ``params.render`` to the clouds stage only).
RENDER_PARAMS: dict[str, Field] = {
    "method": Field("choice", default="paper", choices=("paper", "nearest")),
    # hole fill (pipeline.splat.fill_holes): reach in px, and how many directions must agree
    "max_fill_distance": Field("int", default=MAX_FILL_DISTANCE),
    "fill_min_neighbours": Field("int", default=FILL_MIN_NEIGHBOURS),
    # the paper variant's see-through test (pipeline.splat step 2b); radius 0 = off
    "visibility_radius": Field("int", default=VISIBILITY_RADIUS, check=lambda x: None if x >= 0 else "an integer >= 0"),
    "visibility_tol": Field("float", default=VISIBILITY_TOL, check=lambda x: None if x >= 0 else "a number >= 0"),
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
    offset of each frame's off-path view.  The trainer's ``offpath`` setting uses them.  With
    ``approach`` p > 0 (and ``approach_gap`` [lo, hi] m, ``approach_cone`` rad, ``approach_reach`` m)
    a share p of the frames is rendered instead from a near-contact pose, short of the frame's
    nearest J_geo cloud point ahead and facing it (``viewsynth.approach_offsets``): [dx, dy, dyaw]
    of that pose.
    """

    name = "render"
    version = "4"  # 4: the render kernel defines the bytes (rays and projection: every model, every CPU)
    PARAMS = RENDER_PARAMS

    def __init__(self, out, inputs=None, params=None, config=None, label=None, device: str = "cpu"):
        super().__init__(out, inputs, params, config, label)
        self.params = drop_unset(self.params)
        # Where back-projection, projection and splat run.  Not fingerprinted, like the depth
        # stage's device: a CUDA render is the same shard (the splat is the same bits; the float64
        # projection may round differently in the last bits).
        self.device = str(device)

    def to_device(self, device: str) -> "RenderStage":
        """Render on ``device`` (``exaug run --device``)."""
        self.device = str(device)
        return self

    def _camera(self):
        return Camera.from_manifest(self._camera_dict())

    def _camera_dict(self) -> dict:
        cam = self.config.get("camera")
        if cam:
            return cam
        es, ds = open_inputs(self)
        return ds.backprojection_camera(es, 0).to_manifest()

    def partitions(self) -> list[str]:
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
                                     max_incidence_deg=p.get("max_incidence_deg"),
                                     batch=p["batch"], device=self.device)
        extra = {}
        off = self.config.get("offpath")
        if off:
            offsets = offpath_offsets(range(a, b), off["lateral"], off["yaw"], off.get("seed", 0))
            if off.get("approach"):
                offsets = self._approach(offsets, a, b, off)
            oi, ov = render_range(es, ds, a, b, scale, target, target_lenses(target), method=p["method"],
                                  max_fill_distance=p["max_fill_distance"], fill_min_neighbours=p["fill_min_neighbours"],
                                  visibility_radius=p["visibility_radius"], visibility_tol=p["visibility_tol"],
                                  sky=p["sky"], rel_jump=p["flying_rel_jump"], ratio=p["flying_ratio"],
                                  max_incidence_deg=p.get("max_incidence_deg"),
                                  batch=p["batch"], device=self.device, offsets=offsets)
            extra = {"offpath_image": oi, "offpath_valid": ov, "offpath": offsets}
        save_render_part(work, a, b, es.n_frames, p["block_frames"], image=images, valid=valid, **extra)
        kernel = self.device == "cpu" and splat_kernel.available()
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a},
                          extra={"valid_fraction": float(valid.mean()) if valid.size else 0.0,
                                 "empty_frames": int((~valid.reshape(len(valid), -1).any(axis=1)).sum()),
                                 "render_backend": "kernel" if kernel else "torch",
                                 "render_build": splat_kernel.backend_name() if kernel else "torch"})

    def _approach(self, offsets: np.ndarray, a: int, b: int, off: dict) -> np.ndarray:
        """``offsets`` of frames [a, b) with ``off["approach"]`` of them near-contact poses, from the
        frames' J_geo clouds (``viewsynth.approach_offsets``)."""
        if "clouds" not in self.inputs:
            raise StageError(f"{self.label}: offpath approach views need the input 'clouds' (the J_geo clouds)")
        cs = CloudStore(self.inputs["clouds"].path)
        p0, p1 = int(cs.offsets[a]), int(cs.offsets[b])
        pts = np.asarray(cs.root[CLOUD_POINTS][p0:p1])  # the partition's rows once, not a slice per frame
        return approach_offsets(range(a, b), offsets, pts, cs.offsets[a:b + 1] - p0, float(off["approach"]),
                                off.get("approach_gap", APPROACH_GAP), off["yaw"], off.get("seed", 0),
                                off.get("approach_cone", APPROACH_CONE), off.get("approach_reach", APPROACH_REACH))

    def finalize(self, results, parts, final: Path) -> dict:
        es, ds = open_inputs(self)
        if "clouds" not in self.inputs:
            raise StageError(f"{self.label}: missing input 'clouds' (the clouds store of this depth store)")
        cs = CloudStore(self.inputs["clouds"].path)
        N = es.n_frames
        if cs.n_frames != N or len(cs.offsets) != N + 1:
            raise StoreError(f"{cs.path}: clouds store has {cs.n_frames} frames, the episode store {es.path} {N}")
        target = self._camera()
        notes = coverage_warnings(self, results, N, target)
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
        return {"valid_fraction": (sum(vf) / N) if N else 0.0, "cloud_points": int(cs.offsets[-1]),
                "empty_frames": sum(int(r.extra.get("empty_frames", 0)) for r in results.values()),
                "warnings": notes}


#: Below this fraction of target pixels synthesised (over every frame) a render warns: the target
#: barely overlaps the source's view.  Real pairs go as low as 0.04 (KITTI's 1.65 m high camera to
#: the spherical Theta S at 0.3 m, README "View synthesis against truth").
MIN_COVERAGE = 0.01


def coverage_warnings(stage: "RenderStage", results: dict, n_frames: int, target) -> list[str]:
    """The render's coverage check, from its partitions' ``valid_fraction`` and ``empty_frames``.

    A target camera that passes validation may still see nothing of the source (a principal point
    far off the image, a mount looking backwards or up, fx at either end of the allowed range):
    coverage 0 on every frame is a :class:`StageError` naming the camera (nothing is published;
    black shards would train on nothing); coverage under :data:`MIN_COVERAGE`, or frames with no
    pixel, are warnings naming the camera and the coverage (kept in ``_stage.json``)."""
    name = stage.config.get("camera_name") or stage._camera_dict().get("name") or "the target camera"
    es, _ = open_inputs(stage)
    source = (es.attrs.get("camera") or {}).get("name") or "the source camera"
    frames = sum(r.counts.get("frames_out", 0) for r in results.values())
    covered = sum(r.extra.get("valid_fraction", 0.0) * r.counts.get("frames_out", 0) for r in results.values())
    empty = sum(int(r.extra.get("empty_frames", 0)) for r in results.values())
    coverage = covered / frames if frames else 0.0
    size = f"{target.width}x{target.height}"
    if n_frames and empty >= n_frames:
        raise StageError(f"{stage.label}: target camera {name!r} sees nothing of source camera {source!r}: 0 of "
                         f"its {size} pixels synthesised on every one of the {n_frames} frames; check its fx/fy, "
                         "cx/cy and mount against the source's (nothing published)")
    notes = []
    if coverage < MIN_COVERAGE:
        notes.append(f"target camera {name!r}: {100 * coverage:.2g} % of its {size} pixels synthesised over "
                     f"{n_frames} frames (under {100 * MIN_COVERAGE:g} %): it barely overlaps the view of source "
                     f"camera {source!r}; check its fx/fy, cx/cy and mount")
    if empty:
        notes.append(f"target camera {name!r}: {empty} of {n_frames} frames have no synthesised pixel "
                     "(black training images)")
    return notes


# ----------------------------------------------------------------------------
# Benchmarks (called by `make bench` through exaug.bench)


def _dir_bytes(p: Path) -> int:
    return sum(f.stat().st_size for f in Path(p).rglob("*") if f.is_file()) if Path(p).exists() else 0


def shard_coverage(path) -> dict:
    """How much of its camera a shard's renders fill, over all its frames: ``coverage`` (the
    share of the image's pixels that received colour), ``lens_pixels`` (the share inside the
    camera's lens, the most a render can fill: a true view's coverage) and ``lens_coverage``
    (coverage / lens_pixels)."""
    sh = ShardStore(path)
    filled, n = 0, sh.n_frames
    for a in range(0, n, 256):
        filled += int(np.count_nonzero(sh.read_frames("valid", a, min(n, a + 256))))
    h, w = sh.data["valid"].shape[1:]
    cov = filled / max(1, n * h * w)
    lens = float(np.mean(Camera.from_manifest(sh.attrs["camera"]).valid_mask().numpy()))
    return {"coverage": cov, "lens_pixels": lens, "lens_coverage": cov / lens if lens else 0.0}


def shard_figures(path, reads: int = 200, seed: int = 0) -> dict:
    """Bytes per frame of a shard store (images + masks, clouds), its random-access read rate
    (frames/s: one image, mask and J_geo cloud per read, fresh store handle) and its coverage
    (:func:`shard_coverage`)."""
    path = Path(path)
    sh = ShardStore(path)
    n = max(1, sh.n_frames)
    out = {"frames": sh.n_frames,
           "image_bytes_per_frame": (_dir_bytes(path / "data" / "image") + _dir_bytes(path / "data" / "valid")) / n,
           "cloud_bytes_per_frame": _dir_bytes(path / "clouds") / n,
           "cloud_points_per_frame": float(sh.cloud_offsets[-1]) / n, **shard_coverage(path)}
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
    """Per shard of a finished run: bytes per frame (images vs clouds), random-access read rate and
    coverage (the share of the camera's pixels its renders fill, and of its lens's pixels).
    (The per-frame synthesis rate is pipeline.viewsynth.bench; the fidelity table stages.fidelity.bench.)"""
    out = {}
    shards = sorted(p for p in (Path(run_out) / SHARDS_DIR).glob("*/*.zarr") if (p / "_stage.json").is_file())
    for p in shards:
        f = shard_figures(p)
        key = f"shard_{p.parent.name}_{p.stem}"
        for k in ("image_bytes_per_frame", "cloud_bytes_per_frame", "random_read_fps", "coverage", "lens_coverage"):
            out[f"{key}_{k}"] = f[k]
    if not shards:
        out["shards_skipped"] = f"no finished shards under {Path(run_out) / SHARDS_DIR}"
    return out


__all__ = ["RenderStage", "bench", "shard_coverage", "shard_figures"]
