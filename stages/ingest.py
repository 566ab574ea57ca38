"""The ingest stage: a dataset in its native layout -> one episode store (``exaug.episodes/1``).

Readers (one module per format) turn each source (a RECON file, a GNM trajectory folder, a
KITTI sequence) into validated metadata plus encoded frames; this stage decodes the frames,
converts them to the working size, cleans the episodes and writes the store.

Store layout (N frames, E episodes; working size W x H, default 416 x 128)::

    episodes/<dataset>.zarr/
        data/rgb           (N, H, W, 3) uint8   the source camera's view at the working size (GS
                                                 lens both: the two lenses side by side, 2W wide)
        data/time          (N,) float64 s       from the start of the source file
        data/pose          (N, 3) float64       planar [x m, y m, yaw rad], odometry frame
        data/vel           (N, 2) float64       measured [v m/s, w rad/s] (finite differences
                                                 where the dataset has no velocities)
        data/cmd           (N, 2) float64       commanded [v, w]; NaN unknown
        data/collision     (N,) bool
        data/source_frame  (N,) int64           frame index in its source file
        data/depth_true    (N, H, W) float16    synthetic datasets only: true z-depth [m]
        meta/episode_ends  (E,) int64           cumulative
        _stage.json

    attrs: schema, dataset, format, rate (Hz), robot {radius, v_max, w_max}, camera (the
    source camera at the working size, with its mount: Camera.from_manifest(attrs["camera"])),
    working_size [W, H] (of the stored images), image_kind and lens (gs), episodes [{source, split, truth_id,
    first_source_frame, frames}], truth (the _truth folder relative to the store's parent, or
    null), fingerprint, provenance.

Conversion: a reader's geometric steps (GS: lens crop and rotation), an optional centre crop to
the working aspect (``fit: crop``), then a resize; the same steps go through the camera
library (``Camera.crop/rotate90/resize``), the only place intrinsics change, so the stored
camera matches the stored pixels.  GS with both lenses converts each lens so and stores the
two side by side (``Camera.side_by_side``: a dual-fisheye working camera, 2W x H).  True depth follows the same steps with nearest sampling.

Every frame is accounted for: per source, frames_in = frames_out + frames_skipped, where the
skipped ones are bad input (``--on-error skip``) or removed by cleaning (driving backwards,
episodes shorter than ``min_episode_frames``), each listed in the report with its reason.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import click
import numpy as np

from exaug.pipeline.cliutil import handle_errors, overwrite_option, workers_option
from exaug.pipeline.errors import InputError, StageError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import (
    DATASET_SCHEMA,
    DEFAULT_SOURCE_CAMERA,
    Field,
    check_name,
    default_source_camera,
    default_source_robot,
    load_camera,
    load_dataset,
    load_robot,
    validate,
)
from exaug.pipeline.runner import Input, PartResult, Stage, format_skips, run_stage, sha256, summary_table
from exaug.pipeline.schemas import SERIES, empty_series
from exaug.pipeline.truth import TRUE_DEPTH, TRUTH_DIR, TRUTH_INDEX
from exaug.stages import ingest_gnm, ingest_gs, ingest_kitti, ingest_recon, source_checksums
from exaug.stages.ingest_common import (
    allocated_memmap,
    apply_camera_ops,
    apply_image_ops,
    clean_episodes,
    decode_rgb,
    finite_difference_velocity,
    ops_output_size,
)

READERS = {"kitti": ingest_kitti, "recon": ingest_recon, "gs": ingest_gs, "gnm": ingest_gnm}

#: GS frames carry no timestamps; the camera recorded at about 3 fps (datasets.md).
DEFAULT_RATES = {"gs": 3.0}

RGB_FILE = "rgb.npy"
DEPTH_FILE = "depth_true.npy"


def _positive(x):
    return None if x > 0 else f"a positive number, got {x!r}"


class IngestStage(Stage):
    """Ingest one dataset.  ``inputs={"source": Input(src_path, producer=synth_stage_or_None)}``.

    config: ``format`` (kitti|recon|gs|gnm), ``name`` (dataset name), ``rate`` (Hz or None:
    KITTI reads times.txt), ``robot`` (validated robot dict), ``camera`` (validated source camera
    dict at native resolution, with mount), ``options`` (``sequences``, ``split``, ``split_dir``,
    ``image_kind``, ``lens``, ``pair_window`` as in ``manifests.DATASET_SCHEMA``).
    """

    name = "ingest"
    version = "1"
    #: Frames per zarr shard of data/rgb and data/depth_true; None: stores.DEFAULT_SHARD_FRAMES (tests shrink it)
    shard_frames: int | None = None

    def _shard_frames(self) -> int:
        from exaug.pipeline.stores import DEFAULT_SHARD_FRAMES  # lazy: loads numcodecs, zarr

        return int(self.shard_frames or DEFAULT_SHARD_FRAMES)

    PARAMS = {
        "width": Field("int", default=416, check=_positive),
        "height": Field("int", default=128, check=_positive),
        # stretch: resize the whole (lens) image to the working size, anisotropically if need be
        # (what the official ExAug code does with the 560x560 GS crops); crop: centre-crop to the
        # working aspect first.
        "fit": Field("choice", default="stretch", choices=("stretch", "crop")),
        "max_gap_factor": Field("float", default=3.0, check=_positive),
        "jump_speed_factor": Field("float", default=3.0, check=_positive),
        "backwards_eps_m": Field("float", default=0.01),
        "split_backwards": Field("bool", default=True),
        "min_episode_frames": Field("int", default=8, check=_positive),
    }

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        fmt = self.config.get("format")
        if fmt not in READERS:
            raise StageError(f"ingest: unknown format {fmt!r}; expected one of {', '.join(READERS)}")
        self._listing = None
        self._checksums = None

    # --- sources -------------------------------------------------------------

    @property
    def src(self) -> Path:
        return Path(self.inputs["source"].path)

    @property
    def reader(self):
        return READERS[self.config["format"]]

    def listing(self):
        """(refs, refused): the sources, in partition order, and those refused up front."""
        if self._listing is None:
            opts = self.config.get("options") or {}
            self._listing = self.reader.list_sources(self.src, opts, self.config.get("name") or "")
        return self._listing

    def partitions(self) -> list[str]:
        refs, refused = self.listing()
        if not refs:
            # An empty store that "succeeded" would hide the problem from every later stage.
            why = "; ".join(f"{r['file']}: {r['reason']}" for r in refused) or f"no {self.config['format']} sources found"
            raise StageError(f"{self.src}: nothing to ingest ({why})")
        return [r.key for r in refs]

    def _reader_config(self) -> dict:
        return {"camera": self.config["camera"], "rate": self.config.get("rate"),
                "options": self.config.get("options") or {}}

    # --- one source ----------------------------------------------------------

    def process(self, key: str, work: Path) -> PartResult:
        ref = {r.key: r for r in self.listing()[0]}[key]
        try:
            return self._process(ref, work)
        except InputError as e:
            if self.on_error != "skip":
                raise
            # The whole source is unusable: every frame it has is skipped, with the reason.
            for p in work.iterdir():
                p.unlink()
            return PartResult(
                counts={"frames_in": e.frames, "frames_out": 0, "frames_skipped": e.frames, "frames_bad": e.frames,
                        "sources_in": 1, "sources_skipped": 1, "episodes_out": 0},
                skipped=[dict(e.as_skip(), kind="bad_input", source=ref.rel)],
                extra={"source": ref.rel, "split": ref.split, "episodes": []},
            )

    def checksums(self) -> dict[str, str] | None:
        """The ``options.checksums`` list (:mod:`exaug.stages.source_checksums`), read once per process."""
        path = (self.config.get("options") or {}).get("checksums")
        if path and self._checksums is None:
            self._checksums = source_checksums.read_checksums(path)
        return self._checksums if path else None

    def _process(self, ref, work: Path) -> PartResult:
        p = self.params
        src = self.reader.open_source(self.src, ref, self._reader_config())
        n = src.n
        table = self.checksums()
        files_verified = 0 if table is None else source_checksums.verify_source(
            self.src, ref.rel, table, str(self.config["options"]["checksums"]), frames=n)
        skipped: list[dict] = []
        bad = np.zeros(n, bool)
        for issue in sorted(src.issues, key=lambda i: i.frame):
            if self.on_error != "skip":
                raise InputError(issue.file, issue.reason, frame=issue.frame, frames=1)
            if not bad[issue.frame]:
                bad[issue.frame] = True
                skipped.append({"file": issue.file, "frame": issue.frame, "frames": 1, "reason": issue.reason,
                                "kind": "bad_input", "source": ref.rel})

        # The geometric steps that take a stored image to the working size.  The camera follows
        # the same steps in finalize (the camera library is not needed to move pixels, and
        # keeping torch out of the workers saves seconds of start-up per process).
        native_size = src.image_size or (int(src.camera["width"]), int(src.camera["height"]))
        ops = working_ops(native_size, src.image_ops, p["width"], p["height"], p["fit"])
        W, H = ops_output_size(native_size, ops)  # 2 x width for both lenses of a dual fisheye

        # Decode and convert every usable frame.  Rows of rgb.npy are source frame indices.
        rgb = allocated_memmap(work / RGB_FILE, np.uint8, (n, H, W, 3))
        for k in range(n):
            if bad[k]:
                continue
            try:
                img = decode_rgb(src.encoded(k), src.codec, src.image_file(k), k, size=native_size)
            except InputError as e:
                if self.on_error != "skip":
                    raise
                bad[k] = True
                skipped.append(dict(e.as_skip(), kind="bad_input", source=ref.rel))
                continue
            rgb[k] = apply_image_ops(img, ops)
        rgb.flush()
        del rgb

        robot = self.config["robot"]
        cl = clean_episodes(src.time, src.pose, bad, v_max=float(robot["v_max"]), w_max=float(robot["w_max"]),
                            max_gap_factor=p["max_gap_factor"], jump_speed_factor=p["jump_speed_factor"],
                            backwards_eps_m=p["backwards_eps_m"], split_backwards=p["split_backwards"],
                            min_episode_frames=p["min_episode_frames"])
        for a, cnt, reason in cl.dropped:
            skipped.append({"file": ref.rel, "frame": a, "frames": cnt, "reason": reason, "kind": "cleaning",
                            "source": ref.rel})

        # Per-frame series of the kept frames, episode by episode.
        rows = np.concatenate([np.arange(a, b) for a, b in cl.episodes]) if cl.episodes else np.zeros(0, np.int64)
        if src.vel is not None:
            vel = src.vel[rows] if len(rows) else np.zeros((0, 2))
        else:
            vel = np.concatenate([finite_difference_velocity(src.pose[a:b], src.time[a:b]) for a, b in cl.episodes]) \
                if cl.episodes else np.zeros((0, 2))
        series = {"time": src.time[rows], "pose": src.pose[rows], "vel": vel, "cmd": src.cmd[rows],
                  "collision": src.collision[rows], "source_frame": rows.astype(np.int64)}
        for name, arr in series.items():
            np.save(work / f"{name}.npy", np.ascontiguousarray(arr))

        truth_id = self._ingest_truth(ref, src, ops, rows, native_size, work)

        frames_out = len(rows)
        n_bad = int(bad.sum())
        frames_skipped = n - frames_out
        dropped = sum(c for _a, c, _r in cl.dropped)
        assert n_bad + dropped == frames_skipped, (n_bad, dropped, frames_skipped)  # every frame accounted for
        counts = {"frames_in": n, "frames_out": frames_out, "frames_skipped": frames_skipped, "frames_bad": n_bad,
                  "sources_in": 1, "sources_skipped": 0, "episodes_out": len(cl.episodes), **cl.counts}
        if table is not None:
            counts["files_verified"] = files_verified
        extra = {
            "source": ref.rel, "split": ref.split, "truth_id": truth_id,
            "episodes": [[int(a), int(b)] for a, b in cl.episodes], "native_camera": src.camera,
            "camera_ops": [list(o) for o in src.camera_ops], "ops": [list(o) for o in ops],
            "image_kind": src.image_kind,
            "notes": src.notes, **src.extra,
        }
        return PartResult(counts=counts, skipped=skipped, extra=extra)

    def _ingest_truth(self, ref, src, ops, rows, native_size, work: Path) -> str | None:
        """True depth of a synthetic dataset, through the same steps as the pixels (nearest)."""
        truth_json = self.src / TRUTH_DIR / TRUTH_INDEX
        if not truth_json.is_file():
            return None
        try:
            truth = json.loads(truth_json.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(truth_json, f"a readable JSON ground-truth index: {e}", frames=src.n) from None
        entry = next((e for e in truth.get("episodes", []) if e.get("source") == ref.rel), None)
        if entry is None:
            return None
        path = self.src / TRUTH_DIR / entry["id"] / TRUE_DEPTH
        try:
            depth = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise InputError(path, f"a readable (T, H, W) float16 depth array: {e}", frames=src.n) from None
        want = (src.n, native_size[1], native_size[0])
        if depth.shape != want:
            raise InputError(path, f"true depth of shape {want} (one native-size map per source frame), got "
                             f"{depth.shape}", frames=src.n)
        W, H = ops_output_size(native_size, ops)
        out = allocated_memmap(work / DEPTH_FILE, np.float16, (len(rows), H, W))
        for i, k in enumerate(rows.tolist()):
            out[i] = apply_image_ops(np.asarray(depth[k]), ops, nearest=True)
        out.flush()
        return str(entry["id"])

    # --- the store -----------------------------------------------------------

    def assembly(self, results: dict[str, PartResult], parts: dict[str, Path], folder: Path) -> list[str]:
        """One piece per zarr shard of ``data/rgb`` (and ``data/depth_true``): where a source's frames
        land in the store is known only once every source is decoded (skips, cleaning), so the shards
        are encoded after the partitions, in parallel (:meth:`assemble`), and finalize links them.
        ``folder/layout.json``: the store's frames, shard size and the parts' kept rows, in order; the
        keys carry its hash."""
        from exaug.pipeline.stores import array_spec  # lazy: loads numcodecs, zarr

        used = [(k, r) for k, r in results.items() if r.extra.get("episodes")]
        n = sum(b - a for _k, r in used for a, b in r.extra["episodes"])
        if n == 0:
            return []
        # the parts' frames as decoded: a GS raw frame with both lenses is two lens images wide
        H, W = (int(x) for x in np.load(self.partial_dir / "parts" / used[0][0] / RGB_FILE, mmap_mode="r").shape[1:3])
        per = array_spec((n, H, W, 3), np.uint8, per_frame=True, shard_frames=self._shard_frames())["shards"][0]
        layout = {"n": n, "width": W, "height": H, "per": per,
                  "truth": all(r.extra.get("truth_id") is not None for _k, r in used),
                  "parts": [[k, r.extra["episodes"]] for k, r in used]}
        body = json.dumps(layout, sort_keys=True)
        (folder / "layout.json").write_text(body)
        tag = sha256(body)[:12]
        return [f"shard-{s:07d}-{tag}" for s in range(-(-n // per))]

    def assemble(self, key: str, folder: Path, work: Path) -> PartResult:
        """Shard ``key`` of ``data/rgb`` (and ``data/depth_true``) from the parts' rows
        (:class:`~exaug.pipeline.stores.PartShards`: the bytes finalize would write from the same rows)."""
        from exaug.pipeline.stores import PartShards  # lazy: loads numcodecs, zarr

        lay = json.loads((folder / "layout.json").read_text())
        n, per, W, H = lay["n"], lay["per"], lay["width"], lay["height"]
        s = int(key.split("-")[1])
        a, b = s * per, min(n, (s + 1) * per)
        rgb = np.empty((b - a, H, W, 3), np.uint8)
        depth = np.empty((b - a, H, W), np.float16) if lay["truth"] else None
        off = 0  # the store's first frame of each part
        for k, episodes in lay["parts"]:
            count = sum(e1 - e0 for e0, e1 in episodes)
            if off < b and off + count > a:
                part = self.partial_dir / "parts" / k
                rows_all = np.load(part / RGB_FILE, mmap_mode="r")
                g = off
                for e0, e1 in episodes:  # rows [e0, e1) of the part's rgb.npy are frames [g, g + e1 - e0)
                    lo, hi = max(a, g), min(b, g + e1 - e0)
                    if lo < hi:
                        rgb[lo - a:hi - a] = rows_all[e0 + lo - g:e0 + hi - g]
                    g += e1 - e0
                if depth is not None:  # depth_true.npy holds the kept rows only
                    lo, hi = max(a, off), min(b, off + count)
                    depth[lo - a:hi - a] = np.load(part / DEPTH_FILE, mmap_mode="r")[lo - off:hi - off]
            off += count
        ps = PartShards(work, a, b, n)  # the rows it leaves (none: the piece is a whole shard) go to finalize
        np.save(work / RGB_FILE, ps.encode("data/rgb", rgb, shard_frames=self._shard_frames()))
        if depth is not None:
            np.save(work / DEPTH_FILE, ps.encode("data/depth_true", depth, shard_frames=self._shard_frames()))
        ps.close()
        return PartResult(counts={"frames": b - a})

    def finalize(self, results: dict[str, PartResult], parts: dict[str, Path], final: Path) -> dict:
        used = [(k, r) for k, r in results.items() if r.extra.get("episodes")]
        for _k, r in used:
            r.extra["camera"] = working_camera(r.extra["native_camera"], r.extra["camera_ops"] + r.extra["ops"])
        cams = [r.extra["camera"] for _k, r in used]
        camera = cams[0] if cams else self._fallback_camera()
        per_episode_camera = any(c != camera for c in cams)
        kinds = sorted({r.extra.get("image_kind") for _k, r in used if r.extra.get("image_kind")})
        if len(kinds) > 1:
            raise StageError(f"{self.label}: sources mix image kinds {kinds} (raw dual-fisheye and cropped); set "
                             "image_kind in the dataset manifest or ingest them separately")
        with_truth = [r.extra.get("truth_id") is not None for _k, r in used]
        has_truth = bool(used) and all(with_truth)
        W, H = int(camera["width"]), int(camera["height"])  # the stored images' size (2 lenses: 2 x width)
        lenses = sorted({r.extra.get("lens") for _k, r in used if r.extra.get("lens")})
        if len(lenses) > 1:
            raise StageError(f"{self.label}: sources keep different lenses {lenses} (cropped images hold the front "
                             "lens only); set lens in the dataset manifest or ingest them separately")

        episodes, ends, n_total = [], [], 0
        for _k, r in used:
            for a, b in r.extra["episodes"]:
                n_total += b - a
                ends.append(n_total)
                ep = {"source": r.extra["source"], "split": r.extra.get("split"), "truth_id": r.extra.get("truth_id"),
                      "first_source_frame": int(a), "frames": int(b - a)}
                if per_episode_camera:
                    ep["camera"] = r.extra["camera"]
                episodes.append(ep)
        truth_dir = self.src / TRUTH_DIR
        truth_rel = os.path.relpath(truth_dir.resolve(), self.out.parent.resolve()) if has_truth else None
        rate = self.config.get("rate")
        if rate is None:
            rates = [r.extra.get("rate_from_times") for _k, r in used if r.extra.get("rate_from_times")]
            rate = float(np.median(rates)) if rates else None
        attrs = {
            "dataset": self.config.get("name"), "format": self.config["format"], "rate": rate,
            "robot": self.config["robot"], "camera": camera, "camera_per_episode": per_episode_camera,
            "working_size": [W, H], "image_kind": kinds[0] if kinds else None,
            # the lens(es) kept: both, front or rear (what the sources held, e.g. front for cropped images)
            "lens": (lenses[0] if lenses else (self.config.get("options") or {}).get("lens"))
            if self.config["format"] == "gs" else None,
            "pair_window": (self.config.get("options") or {}).get("pair_window"),
            "episodes": episodes, "truth": truth_rel, "fingerprint": self.fingerprint(),
            "provenance": {"stage": self.name, "version": self.version, "format": self.config["format"],
                           # relative to the store's folder, like `truth`: a moved run stays valid
                           "source": os.path.relpath(self.src.resolve(), self.out.parent.resolve()),
                           "params": self.params,
                           "native_camera": used[0][1].extra.get("native_camera") if used else self.config["camera"],
                           "camera_steps": used[0][1].extra.get("ops") if used else None},
        }
        # zarr only here (the parent's finalize): workers that only decode need not import it
        from exaug.pipeline.stores import (  # lazy: loads numcodecs, zarr
            DEFAULT_SHARD_FRAMES,
            EPISODES_SCHEMA,
            StoreWriter,
        )

        w = StoreWriter(final, EPISODES_SCHEMA, attrs)
        rgb = w.appender("data/rgb", (n_total, H, W, 3), np.uint8, per_frame=True, shard_frames=self._shard_frames())
        depth = (w.appender("data/depth_true", (n_total, H, W), np.float16, per_frame=True,
                            shard_frames=self._shard_frames()) if has_truth else None)
        cols = {name: [] for name in SERIES}
        block = DEFAULT_SHARD_FRAMES  # frames copied at a time: one zarr shard
        for piece in self.assembled.values():  # the shards the assembly pieces encoded: linked
            rgb.append_part(piece, np.load(piece / RGB_FILE))
            if depth is not None:
                depth.append_part(piece, np.load(piece / DEPTH_FILE))
        for k, r in used:
            part = parts[k]
            if not self.assembled:  # called without the runner's assembly: the rows themselves
                rows_all = np.load(part / RGB_FILE, mmap_mode="r")
                for a, b in r.extra["episodes"]:
                    for s in range(a, b, block):
                        rgb.append(np.asarray(rows_all[s:min(b, s + block)]))
                if depth is not None:
                    d = np.load(part / DEPTH_FILE, mmap_mode="r")
                    for s in range(0, len(d), block):
                        depth.append(np.asarray(d[s:s + block]))
            for name in SERIES:
                cols[name].append(np.load(part / f"{name}.npy"))
        for name, (dtype, _shape) in SERIES.items():
            arr = np.concatenate(cols[name]) if cols[name] else empty_series(name)
            w.write(f"data/{name}", arr.astype(dtype))
        w.write("meta/episode_ends", np.asarray(ends, np.int64))
        w.close()

        sources = [{"source": r.extra.get("source"), "partition": k, "frames_in": r.counts.get("frames_in", 0),
                    "frames_out": r.counts.get("frames_out", 0), "frames_skipped": r.counts.get("frames_skipped", 0),
                    "episodes": len(r.extra.get("episodes") or [])} for k, r in results.items()]
        refused = self.listing()[1]
        notes = sorted({n for _k, r in used for n in r.extra.get("notes", [])})
        return {"sources": sources, "refused": refused, "notes": notes, "frames_stored": n_total,
                "episodes_stored": len(ends), "depth_true": has_truth}

    def _fallback_camera(self) -> dict:
        """The working camera when no source survived (an empty store still says what it would hold)."""
        c = self.config["camera"]
        pre = []
        if self.config["format"] == "gs" and c.get("model") == "dual_fisheye":
            pre = ingest_gs.lens_ops((self.config.get("options") or {}).get("lens") or ingest_gs.DEFAULT_LENS)
        ops = working_ops((c["width"], c["height"]), pre, self.params["width"], self.params["height"],
                          self.params["fit"])
        return working_camera(c, ops)


def working_ops(size: tuple[int, int], image_ops: list, W: int, H: int, fit: str) -> list:
    """A reader's steps, then (``fit: crop``) a centre crop to the W:H aspect, then the resize to W x H.
    Steps ending in ``side_by_side`` (two lens images of one frame) get the crop and resize on each
    side: the stored image is then 2W x H."""
    ops = [tuple(o) for o in image_ops]
    if ops and ops[-1][0] == "side_by_side":
        _, a, b = ops[-1]
        return ops[:-1] + [("side_by_side", working_ops(size, list(ops[:-1]) + list(a), W, H, fit)[len(ops) - 1:],
                            working_ops(size, list(ops[:-1]) + list(b), W, H, fit)[len(ops) - 1:])]
    if fit == "crop":
        w, h = ops_output_size(size, ops)
        if w * H > h * W:
            cw = int(round(h * W / H))
            ops.append(("crop", (w - cw) // 2, 0, cw, h))
        elif w * H < h * W:
            ch = int(round(w * H / W))
            ops.append(("crop", 0, (h - ch) // 2, w, ch))
    ops.append(("resize", W, H))
    return ops


def working_camera(native: dict, ops: list) -> dict:
    """The manifest dict of ``native`` after ``ops``, through the camera library."""
    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    return apply_camera_ops(Camera.from_manifest(native), [tuple(o) for o in ops]).to_manifest()


# ----------------------------------------------------------------------------
# Building the stage from the command line or a dataset manifest


def ingest_options(options: dict) -> dict:
    """A dataset's options as the stage's config holds them (all of it is fingerprinted): paths as
    strings, and a ``checksums`` list (absolute) with the sha256 of its content beside it, since
    the list's content, not only its path, decides whether an earlier ingest still holds."""
    opts = {k: (str(v) if isinstance(v, Path) else v) for k, v in options.items()}
    if opts.get("checksums") is None:
        opts.pop("checksums", None)  # absent, not None: ingests without a list keep their fingerprint
    else:
        table = source_checksums.read_checksums(opts["checksums"])  # read (and refused) by the name given
        opts["checksums"] = str(Path(opts["checksums"]).resolve())
        opts["checksums_sha256"] = source_checksums.digest(table)
    return opts


def stage_from_args(fmt: str, src: Path, out: Path, camera: dict, robot: dict, rate: float | None,
                    name: str | None = None, options: dict | None = None, params: dict | None = None,
                    producer: Stage | None = None) -> IngestStage:
    opts = {"sequences": None, "split": "all", "split_dir": None, "image_kind": "auto", "lens": ingest_gs.DEFAULT_LENS,
            "pair_window": None}
    opts.update(options or {})
    opts = ingest_options(opts)
    if fmt in ("recon", "gnm") and rate is None:
        raise StageError(f"ingest: format {fmt} stores no timestamps; give the frame rate (--rate HZ or the "
                         "dataset manifest's rate)")
    # --rate and --name get the dataset manifest's checks: a NaN rate would be stored as every frame's
    # time, and the name is stored as the dataset attribute that exports turn into file names.
    if rate is not None:  # a check only: the value (and so the fingerprint) stays the caller's
        validate({"rate": rate}, {"rate": DATASET_SCHEMA["rate"]}, "exaug ingest", Path("."), "--")
    config = {"format": fmt, "name": name or Path(out).stem.removesuffix(".zarr"), "rate": rate, "robot": robot,
              "camera": camera, "options": opts}
    check_name(config["name"], "exaug ingest", "--name" if name else "--out (its name is the dataset's name)")
    return IngestStage(out, inputs={"source": Input(Path(src), producer=producer)}, params=params or {},
                       config=config, label=f"ingest:{config['name']}")


def stage_from_manifest(path: Path, out: Path, params: dict | None = None, producer: Stage | None = None,
                        src: Path | None = None, checksums: Path | None = None) -> IngestStage:
    ds = load_dataset(path)
    options = dict(ds.options, checksums=checksums) if checksums is not None else ds.options
    return stage_from_args(ds.format, src or ds.source, out, ds.camera, ds.robot, ds.rate, name=ds.name,
                           options=options, params=params, producer=producer)


@click.command("ingest")
@click.option("--manifest", "manifest", type=click.Path(dir_okay=False, path_type=Path),
              help="A dataset manifest (format, source, rate, robot, camera); replaces --format/--src.")
@click.option("--format", "fmt", type=click.Choice(sorted(READERS)), help="The source's native layout.")
@click.option("--src", type=click.Path(path_type=Path), help="The dataset in its native layout.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="The episode store to write (.zarr).")
@click.option("--camera", type=click.Path(dir_okay=False, path_type=Path),
              help="Source camera manifest (native resolution, with mount). Default per format.")
@click.option("--robot", type=click.Path(dir_okay=False, path_type=Path), help="Robot manifest. Default per format.")
@click.option("--rate", type=float, help="Frame rate in Hz (RECON and GNM files do not store it).")
@click.option("--name", help="Dataset name recorded in the store (default: the store's name).")
@click.option("--sequences", help="KITTI: comma-separated sequences (default: all with poses).")
@click.option("--split", type=click.Choice(["all", "train", "test"]), default="all", show_default=True,
              help="GNM/GS: which traj_names.txt split to ingest.")
@click.option("--split-dir", type=click.Path(file_okay=False, path_type=Path), help="GNM/GS: where splits live.")
@click.option("--image-kind", type=click.Choice(["auto", "raw_dual", "cropped"]), default="auto", show_default=True,
              help="GS: raw dual-fisheye frames or cropped front fisheye (auto: from the image size).")
@click.option("--lens", type=click.Choice(ingest_gs.LENS_CHOICES), default=ingest_gs.DEFAULT_LENS, show_default=True,
              help="GS raw frames: which lens to keep (both: side by side, a dual-fisheye camera).")
@click.option("--checksums", type=click.Path(dir_okay=False, path_type=Path),
              help="A sha256sum list of source files (paths relative to --src): each source's listed files "
                   "are verified before its frames are decoded.")
@click.option("--width", type=int, default=416, show_default=True, help="Working width (px, per lens).")
@click.option("--height", type=int, default=128, show_default=True, help="Working height (px).")
@click.option("--min-episode-frames", type=int, default=8, show_default=True,
              help="Episodes shorter than this are dropped (and counted).")
@click.option("--on-error", type=click.Choice(["fail", "skip"]), default="fail", show_default=True,
              help="fail: stop at the first bad input; skip: drop it and record why.")
@workers_option
@overwrite_option
@handle_errors
def ingest_cmd(manifest, fmt, src, out, camera, robot, rate, name, sequences, split, split_dir, image_kind,
                lens, checksums, width, height, min_episode_frames, on_error, workers, overwrite):
    """Ingest a GS / RECON / KITTI / GNM-format dataset into an episode store."""
    params = {"width": width, "height": height, "min_episode_frames": min_episode_frames}
    if manifest is not None:
        stage = stage_from_manifest(manifest, out, params=params, src=src, checksums=checksums)
    else:
        if fmt is None or src is None:
            raise click.UsageError("give --manifest DATASET.yaml, or --format and --src")
        if fmt not in DEFAULT_SOURCE_CAMERA and (camera is None or robot is None):
            raise click.UsageError(f"format {fmt} has no default camera/robot: give --camera and --robot")
        cam = load_camera(camera) if camera else default_source_camera(fmt)
        rob = load_robot(robot) if robot else default_source_robot(fmt)
        options = {"sequences": [s.strip() for s in sequences.split(",") if s.strip()] if sequences else None,
                   "split": split, "split_dir": str(split_dir.resolve()) if split_dir else None,
                   "image_kind": image_kind, "lens": lens, "checksums": checksums}
        stage = stage_from_args(fmt, src, out, cam, rob,
                                rate if rate is not None else DEFAULT_RATES.get(fmt), name=name, options=options,
                                params=params)
    outcome = run_stage(stage, make_executor(workers), on_error=on_error, overwrite=overwrite)
    click.echo(summary_table([outcome]))
    skips = format_skips([outcome])
    if skips:
        click.echo(skips)
    for r in outcome.report.get("refused", []):
        click.echo(f"  refused {r['file']}: {r['reason']}")
    c = outcome.report.get("counts", {})
    click.echo(f"{stage.out}: {outcome.report.get('episodes_stored', c.get('episodes_out', 0))} episodes, "
               f"{outcome.report.get('frames_stored', c.get('frames_out', 0))} frames "
               f"({c.get('frames_skipped', 0)} skipped)")
