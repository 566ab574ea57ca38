"""The ingest stage: a dataset in its native layout -> one episode store (``exaug.episodes/1``).

Readers (one module per format) turn each source (a RECON file, a GNM trajectory folder, a
KITTI sequence) into validated metadata plus encoded frames; this stage decodes the frames,
converts them to the working size, cleans the episodes and writes the store.  A partition is a
source, or a frame range of a long one; the driver cleans each source's ranges together.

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
from dataclasses import dataclass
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
from exaug.pipeline.runner import (
    Input,
    PartResult,
    Stage,
    format_skips,
    frame_blocks,
    frame_range_key,
    partition_range,
    run_stage,
    sha256,
    summary_table,
)
from exaug.pipeline.schemas import SERIES, empty_series
from exaug.pipeline.truth import TRUE_DEPTH, TRUTH_DIR, TRUTH_INDEX
from exaug.stages import ingest_gnm, ingest_gs, ingest_kitti, ingest_recon, source_checksums
from exaug.stages.ingest_common import (
    Cleaning,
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


#: Frames per ingest partition of a long source (a KITTI sequence, a RECON file, a GNM folder)
#: unless ``--partition-frames`` says otherwise: four zarr shards' worth, so that one sequence
#: spreads over workers while each partition still amortises opening its source.
SOURCE_PARTITION_FRAMES = 1024
#: Between a source's key and its frame range in a partition key (never in a source key: safe_key).
RANGE_MARK = "@"


@dataclass
class CleanSource:
    """One source after cleaning: its partitions in frame order, its episodes as [a, b) source
    frames (none if refused: ``refused`` says why), the cleaning that made them, and the source's
    (n,) times [s] and (n, 3) planar poses it cleaned (None if refused)."""

    rel: str
    keys: list[str]
    episodes: list[tuple[int, int]]
    cl: Cleaning | None = None
    refused: str | None = None
    time: np.ndarray | None = None
    pose: np.ndarray | None = None

    @property
    def frames_out(self) -> int:
        return sum(b - a for a, b in self.episodes)

    def kept(self) -> np.ndarray:
        """The source frames kept, in store order."""
        return np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in self.episodes])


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
        self._cleaned: list[CleanSource] | None = None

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
        """One key per source (``<source>``), or per frame range of a long one
        (``<source>@frames-AAAAAAA-BBBBBBB``: at most ``partition_frames`` frames, ``--partition-frames``;
        unset: :data:`SOURCE_PARTITION_FRAMES`) where its reader counts its frames up front.  The
        size is scheduling, not content: a source's frames are cleaned together in the driver
        (:meth:`cleaned`) and the store's bytes are the same for any size."""
        refs, refused = self.listing()
        if not refs:
            # An empty store that "succeeded" would hide the problem from every later stage.
            why = "; ".join(f"{r['file']}: {r['reason']}" for r in refused) or f"no {self.config['format']} sources found"
            raise StageError(f"{self.label}: {self.src}: nothing to ingest ({why})")
        size = int(self.partition_frames or SOURCE_PARTITION_FRAMES)
        keys = []
        for ref in refs:
            n = self.reader.count_frames(self.src, ref, self._reader_config())
            if n is None or n <= size:
                keys.append(ref.key)
            else:
                keys += [f"{ref.key}{RANGE_MARK}{frame_range_key(a, b)}" for a, b in frame_blocks(n, size)]
        return keys

    def _reader_config(self) -> dict:
        return {"camera": self.config["camera"], "rate": self.config.get("rate"),
                "options": self.config.get("options") or {}}

    # --- one partition: a source, or a frame range of one -------------------

    def process(self, key: str, work: Path) -> PartResult:
        source_key, _, frames = key.partition(RANGE_MARK)
        ref = {r.key: r for r in self.listing()[0]}[source_key]
        span = partition_range(frames) if frames else None
        try:
            return self._process(ref, span, work)
        except InputError as e:
            if self.on_error != "skip":
                raise
            # The whole source is unusable: every frame this partition holds is skipped, with the reason.
            for p in work.iterdir():
                p.unlink()
            m = e.frames if span is None else span[1] - span[0]
            first = span is None or span[0] == 0
            skip = dict(e.as_skip(), frames=m, kind="bad_input", source=ref.rel)
            if span is not None:
                skip["frame"] = e.frame if e.frame is not None and span[0] <= e.frame < span[1] else span[0]
            return PartResult(
                counts={"frames_in": m, "frames_out": 0, "frames_skipped": m, "frames_bad": m,
                        "sources_in": int(first), "sources_skipped": int(first), "episodes_out": 0},
                skipped=[skip], extra={"source": ref.rel, "split": ref.split, "unusable": e.expected,
                                       "frames": list(span) if span else [0, m]},
            )

    def checksums(self) -> dict[str, str] | None:
        """The ``options.checksums`` list (:mod:`exaug.stages.source_checksums`), read once per process."""
        path = (self.config.get("options") or {}).get("checksums")
        if path and self._checksums is None:
            self._checksums = source_checksums.read_checksums(path)
        return self._checksums if path else None

    def _process(self, ref, span: tuple[int, int] | None, work: Path) -> PartResult:
        """Decode frames ``span`` = [a, b) of source ``ref`` (None: all).  ``work`` receives, one row
        per frame of the range: rgb.npy (zeros where bad), bad.npy, the raw series (time, pose, cmd,
        collision; vel where the source measures it) and depth_true.npy (synthetic sources)."""
        p = self.params
        config = self._reader_config()
        if span is not None:
            config["frames"] = span
        src = self.reader.open_source(self.src, ref, config)
        n = src.n
        a, b = span or (0, n)
        if b > n:
            raise InputError(self.src / ref.rel, f"frames {a}..{b - 1} as planned; the source has {n} (it changed "
                             "during the run)", frames=b - a)
        table = self.checksums() if a == 0 else None  # the source's files, once
        files_verified = 0 if table is None else source_checksums.verify_source(
            self.src, ref.rel, table, str(self.config["options"]["checksums"]), frames=n)
        skipped: list[dict] = []
        bad = np.zeros(b - a, bool)
        for issue in sorted(src.issues, key=lambda i: i.frame):
            if not a <= issue.frame < b:
                continue
            if self.on_error != "skip":
                raise InputError(issue.file, issue.reason, frame=issue.frame, frames=1)
            if not bad[issue.frame - a]:
                bad[issue.frame - a] = True
                skipped.append({"file": issue.file, "frame": issue.frame, "frames": 1, "reason": issue.reason,
                                "kind": "bad_input", "source": ref.rel})

        # The geometric steps that take a stored image to the working size.  The camera follows
        # the same steps in finalize (the camera library is not needed to move pixels, and
        # keeping torch out of the workers saves seconds of start-up per process).
        native_size = src.image_size or (int(src.camera["width"]), int(src.camera["height"]))
        ops = working_ops(native_size, src.image_ops, p["width"], p["height"], p["fit"])
        W, H = ops_output_size(native_size, ops)  # 2 x width for both lenses of a dual fisheye

        # Decode and convert every usable frame.  Row i of rgb.npy is source frame a + i.
        rgb = allocated_memmap(work / RGB_FILE, np.uint8, (b - a, H, W, 3))
        for k in range(a, b):
            if bad[k - a]:
                continue
            try:
                img = decode_rgb(src.encoded(k), src.codec, src.image_file(k), k, size=native_size)
            except InputError as e:
                if self.on_error != "skip":
                    raise
                bad[k - a] = True
                skipped.append(dict(e.as_skip(), kind="bad_input", source=ref.rel))
                continue
            rgb[k - a] = apply_image_ops(img, ops)
        rgb.flush()
        del rgb

        series = {"time": src.time, "pose": src.pose, "cmd": src.cmd, "collision": src.collision, "bad": None}
        if src.vel is not None:
            series["vel"] = src.vel
        for name, arr in series.items():
            np.save(work / f"{name}.npy", np.ascontiguousarray(bad if arr is None else arr[a:b]))
        truth_id = self._ingest_truth(ref, src, ops, a, b, native_size, work)

        counts = {"frames_in": b - a, "frames_bad": int(bad.sum()), "sources_in": int(a == 0), "sources_skipped": 0}
        if table is not None:
            counts["files_verified"] = files_verified
        extra = {
            "source": ref.rel, "split": ref.split, "truth_id": truth_id, "frames": [a, b], "source_frames": n,
            "measured_vel": src.vel is not None, "native_camera": src.camera,
            "camera_ops": [list(o) for o in src.camera_ops], "ops": [list(o) for o in ops],
            "image_kind": src.image_kind,
            "notes": src.notes, **src.extra,
        }
        return PartResult(counts=counts, skipped=skipped, extra=extra)

    def _ingest_truth(self, ref, src, ops, a: int, b: int, native_size, work: Path) -> str | None:
        """True depth of frames [a, b) of a synthetic dataset, through the same steps as the pixels (nearest)."""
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
        out = allocated_memmap(work / DEPTH_FILE, np.float16, (b - a, H, W))
        for k in range(a, b):
            out[k - a] = apply_image_ops(np.asarray(depth[k]), ops, nearest=True)
        out.flush()
        return str(entry["id"])

    # --- the driver: each source's partitions together ------------------------

    def cleaned(self, results: dict[str, PartResult], parts: dict[str, Path]) -> list[CleanSource]:
        """Every usable source, its partitions' frames cleaned together (in the driver: cleaning
        needs all of a source's frames, and it is cheap), in partition order; computed once."""
        if self._cleaned is not None:
            return self._cleaned
        robot, p = self.config["robot"], self.params
        by_source: dict[str, list[str]] = {}
        for k, r in results.items():
            by_source.setdefault(r.extra["source"], []).append(k)
        out: list[CleanSource] = []
        for rel, keys in by_source.items():
            keys = sorted(keys, key=lambda k: results[k].extra["frames"][0])
            if any(results[k].extra.get("unusable") for k in keys):
                # a source refused in one partition (its checksums are verified in its first) is refused whole
                why = next(results[k].extra["unusable"] for k in keys if results[k].extra.get("unusable"))
                out.append(CleanSource(rel, keys, [], refused=why))
                continue
            time, pose, bad = (np.concatenate([np.load(parts[k] / f"{name}.npy") for k in keys])
                               for name in ("time", "pose", "bad"))
            cl = clean_episodes(time, pose, bad, v_max=float(robot["v_max"]), w_max=float(robot["w_max"]),
                                max_gap_factor=p["max_gap_factor"], jump_speed_factor=p["jump_speed_factor"],
                                backwards_eps_m=p["backwards_eps_m"], split_backwards=p["split_backwards"],
                                min_episode_frames=p["min_episode_frames"])
            cs = CleanSource(rel, keys, [(int(e0), int(e1)) for e0, e1 in cl.episodes], cl=cl, time=time, pose=pose)
            dropped = sum(c for _a, c, _r in cl.dropped)
            assert int(bad.sum()) + dropped == len(bad) - cs.frames_out, rel  # every frame accounted for
            out.append(cs)
        self._cleaned = out
        return out

    def driver_results(self, results: dict[str, PartResult], parts: dict[str, Path]) -> dict[str, PartResult]:
        """What cleaning found, per source, reported under the source's first partition: the frames
        it kept and the episodes it made, the frames it dropped (with the reason); a source refused
        in one of its partitions has its other partitions' frames skipped with that reason."""
        found: dict[str, PartResult] = {}
        for cs in self.cleaned(results, parts):
            if cs.refused is not None:
                for i, k in enumerate(cs.keys):
                    r = results[k]
                    if r.extra.get("unusable"):
                        continue
                    a, b = r.extra["frames"]
                    found[k] = PartResult(
                        counts={"frames_out": 0, "frames_skipped": b - a, "frames_bad": b - a - r.counts["frames_bad"],
                                "episodes_out": 0, "sources_skipped": int(i == 0)},
                        skipped=[{"file": cs.rel, "frame": a, "frames": b - a, "kind": "bad_input", "source": cs.rel,
                                  "reason": f"the source was refused in another of its partitions: {cs.refused}"}])
                continue
            found[cs.keys[0]] = PartResult(
                counts={"frames_out": cs.frames_out, "frames_skipped": len(cs.time) - cs.frames_out,
                        "episodes_out": len(cs.episodes), **cs.cl.counts})
            for a, cnt, reason in cs.cl.dropped:  # under the partition of the first frame dropped
                k = next(k for k in reversed(cs.keys) if results[k].extra["frames"][0] <= a)
                found.setdefault(k, PartResult()).skipped.append(
                    {"file": cs.rel, "frame": a, "frames": cnt, "reason": reason, "kind": "cleaning", "source": cs.rel})
        return found

    @staticmethod
    def _rows(cs: CleanSource, results: dict[str, PartResult]) -> list[tuple[str, int, int]]:
        """The kept frames of source ``cs`` in store order, as (partition, first row, end row) of its parts' files."""
        rows = []
        for e0, e1 in cs.episodes:
            for k in cs.keys:
                a, b = results[k].extra["frames"]
                lo, hi = max(a, e0), min(b, e1)
                if lo < hi:
                    rows.append((k, lo - a, hi - a))
        return rows

    def _used(self, results, parts) -> list[tuple[CleanSource, PartResult]]:
        """The sources that kept frames, each with its first partition's result (camera, split, truth)."""
        return [(cs, results[cs.keys[0]]) for cs in self.cleaned(results, parts) if cs.episodes]

    # --- the store -----------------------------------------------------------

    def assembly(self, results: dict[str, PartResult], parts: dict[str, Path], folder: Path) -> list[str]:
        """One piece per zarr shard of ``data/rgb`` (and ``data/depth_true``): where a source's frames
        land in the store is known only once every source is decoded and cleaned (skips, cleaning), so
        the shards are encoded after the partitions, in parallel (:meth:`assemble`), and finalize
        links them.  ``folder/layout.json``: the store's frames, shard size and the parts' kept rows,
        in order; the keys carry its hash."""
        from exaug.pipeline.stores import array_spec  # lazy: loads numcodecs, zarr

        used = self._used(results, parts)
        rows = [list(r) for cs, _r in used for r in self._rows(cs, results)]
        n = sum(hi - lo for _k, lo, hi in rows)
        if n == 0:
            return []
        # the parts' frames as decoded: a GS raw frame with both lenses is two lens images wide
        H, W = (int(x) for x in np.load(parts[rows[0][0]] / RGB_FILE, mmap_mode="r").shape[1:3])
        per = array_spec((n, H, W, 3), np.uint8, per_frame=True, shard_frames=self._shard_frames())["shards"][0]
        layout = {"n": n, "width": W, "height": H, "per": per,
                  "truth": all(r.extra.get("truth_id") is not None for _cs, r in used), "rows": rows}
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
        g = 0  # the store's frame of each run of rows
        for k, r0, r1 in lay["rows"]:
            lo, hi = max(a, g), min(b, g + r1 - r0)
            if lo < hi:
                part = self.partial_dir / "parts" / k
                rgb[lo - a:hi - a] = np.load(part / RGB_FILE, mmap_mode="r")[r0 + lo - g:r0 + hi - g]
                if depth is not None:
                    depth[lo - a:hi - a] = np.load(part / DEPTH_FILE, mmap_mode="r")[r0 + lo - g:r0 + hi - g]
            g += r1 - r0
        ps = PartShards(work, a, b, n)  # the rows it leaves (none: the piece is a whole shard) go to finalize
        np.save(work / RGB_FILE, ps.encode("data/rgb", rgb, shard_frames=self._shard_frames()))
        if depth is not None:
            np.save(work / DEPTH_FILE, ps.encode("data/depth_true", depth, shard_frames=self._shard_frames()))
        ps.close()
        return PartResult(counts={"frames": b - a})

    def finalize(self, results: dict[str, PartResult], parts: dict[str, Path], final: Path) -> dict:
        used = self._used(results, parts)
        for _cs, r in used:
            r.extra["camera"] = working_camera(r.extra["native_camera"], r.extra["camera_ops"] + r.extra["ops"])
        cams = [r.extra["camera"] for _cs, r in used]
        camera = cams[0] if cams else self._fallback_camera()
        per_episode_camera = any(c != camera for c in cams)
        kinds = sorted({r.extra.get("image_kind") for _cs, r in used if r.extra.get("image_kind")})
        if len(kinds) > 1:
            raise StageError(f"{self.label}: sources mix image kinds {kinds} (raw dual-fisheye and cropped); set "
                             "image_kind in the dataset manifest or ingest them separately")
        with_truth = [r.extra.get("truth_id") is not None for _cs, r in used]
        has_truth = bool(used) and all(with_truth)
        W, H = int(camera["width"]), int(camera["height"])  # the stored images' size (2 lenses: 2 x width)
        lenses = sorted({r.extra.get("lens") for _cs, r in used if r.extra.get("lens")})
        if len(lenses) > 1:
            raise StageError(f"{self.label}: sources keep different lenses {lenses} (cropped images hold the front "
                             "lens only); set lens in the dataset manifest or ingest them separately")

        episodes, ends, n_total = [], [], 0
        for cs, r in used:
            for a, b in cs.episodes:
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
            rates = [r.extra.get("rate_from_times") for _cs, r in used if r.extra.get("rate_from_times")]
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
        for piece in self.assembled.values():  # every frame's shards, as the assembly pieces encoded them: linked
            rgb.append_part(piece, np.load(piece / RGB_FILE))
            if depth is not None:
                depth.append_part(piece, np.load(piece / DEPTH_FILE))
        cols: dict[str, list[np.ndarray]] = {name: [] for name in SERIES}
        for cs, r in used:
            rows = self._rows(cs, results)
            if not self.assembled:  # no assembly pieces (tests/test_scale.py's driver-encoded reference): the rows
                for file, app in ((RGB_FILE, rgb), (DEPTH_FILE, depth)):
                    for k, r0, r1 in rows if app is not None else ():
                        arr = np.load(parts[k] / file, mmap_mode="r")
                        for s0 in range(r0, r1, DEFAULT_SHARD_FRAMES):  # one zarr shard's frames at a time
                            app.append(np.asarray(arr[s0:min(r1, s0 + DEFAULT_SHARD_FRAMES)]))
            kept = cs.kept()
            cols["time"].append(cs.time[kept])
            cols["pose"].append(cs.pose[kept])
            cols["source_frame"].append(kept)
            for name in ("cmd", "collision", *(("vel",) if r.extra["measured_vel"] else ())):
                cols[name].append(np.concatenate([np.load(parts[k] / f"{name}.npy")[r0:r1] for k, r0, r1 in rows]))
            if not r.extra["measured_vel"]:
                cols["vel"] += [finite_difference_velocity(cs.pose[a:b], cs.time[a:b]) for a, b in cs.episodes]
        for name, (dtype, _shape) in SERIES.items():
            arr = np.concatenate(cols[name]) if cols[name] else empty_series(name)
            w.write(f"data/{name}", arr.astype(dtype))
        w.write("meta/episode_ends", np.asarray(ends, np.int64))
        w.close()

        sources = []
        for cs in self.cleaned(results, parts):
            rs = [results[k] for k in cs.keys]
            f_in = sum(r.counts.get("frames_in", 0) for r in rs)
            sources.append({"source": cs.rel, "partitions": cs.keys, "frames_in": f_in, "frames_out": cs.frames_out,
                            "frames_skipped": f_in - cs.frames_out, "episodes": len(cs.episodes)})
        refused = self.listing()[1]
        notes = sorted({n for _cs, r in used for n in r.extra.get("notes", [])})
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
