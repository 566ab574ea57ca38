"""Export shards for external trainers: GNM/ViNT folders, webdataset tars, a Zarr format 2 copy, LeRobot.

``exaug export --shard SHARD --format webdataset --out DIR``::

    DIR/<dataset>-<camera>-000000.tar ...   min(1000, ceil(N / 8)) frames a tar by default, so
                                            up to 8 DataLoader workers get data; a sample is
        <key>.png          (h, w, 3) uint8 target view, lossless
        <key>.valid.npy    (h, w) bool, the pixels that received colour
        <key>.time.npy     () float64 s            <key>.pose.npy   (3,) float64 [x, y, yaw] m, rad
        <key>.vel.npy      (2,) float64 [v, w]     <key>.cmd.npy    (2,) float64, NaN unknown
        <key>.collision.npy () bool
        <key>.cloud.npy    (P, 4) float32 J_geo cloud [x, y, z, w^g] in the robot frame of the
                           frame (m, m^2), zero rows (weight 0) past <key>.cloud_n.npy () int64;
                           P is the shard's largest cloud (or --cloud-points)
        <key>.json         {"dataset", "camera", "episode", "frame", "source_frame"}
    DIR/info.json          the shard's attributes (camera with its mount, robot, rate, ...),
                           episode_ends, the tars with their frame ranges, the fields
    key = <dataset>_<camera>_e<episode:05d>_f<frame:06d> (dots as '-'); tar members have
    mtime 0 so the same shard exports to the same bytes.

``--format gnm`` (visualnav-transformer: GNM, ViNT, NoMaD)::

    DIR/<source>_<k>/0.jpg ... (T-1).jpg, traj_data.pkl {"position": (T, 2), "yaw": (T,)} float64
                   one folder per episode, named after its source trajectory (k: the
                   episode's index among those cut from that source)
    DIR/traj_names.txt
    DIR/data_config.yaml   ``<name>: {metric_waypoint_spacing: ...}`` in ViNT's form (measured)
    DIR/vint_datasets.yaml the entry for ``datasets:`` of ViNT's training config
    DIR/info.json          as above, with the exported camera (after --crop / --pad)

``--crop 4:3`` centre-crops the images as ViNT's loader would anyway (so what is on disk is what
ViNT trains on, and the exported camera says so); ``--pad 4:3`` pads them with black so
that ViNT's 4:3 centre crop keeps every pixel.

``--format zarr2`` (diffusion_policy's ReplayBuffer, zarr 2 API)::

    DIR/data/<key>         the shard's data/ arrays, chunked along frames only: images about
                           2 MB a chunk (masks the same frames), the series 65536 rows; Blosc-zstd
    DIR/meta/episode_ends  (E,) int64
    DIR/clouds/{points, weights, offsets}   the shard's ragged clouds (outside data/: they are
                           not per frame)
    DIR/.zattrs            the shard's attributes, with zarr_format 2

``--format lerobot`` (LeRobot v3.0, images in the parquet, no video; stages/export_lerobot.py)::

    DIR/data/chunk-000/file-000.parquet  a row per frame:
        observation.image  (h, w, 3) PNG          observation.state (3,) float32 [x, y, yaw]
        action             (2,) float32 [v, w], the measured velocity (every dataset has one)
        exaug.cmd          (2,) float32 commanded [v, w], 0 where exaug.cmd_known is false
        exaug.valid        (h, w) bool            exaug.cloud (P, 4) float32 and exaug.cloud_n,
                           padded as the webdataset export's
        exaug.collision, exaug.source_frame
        timestamp          float32 s since the episode's first frame (the shard's times)
        frame_index, episode_index, index, task_index
    DIR/meta/info.json     fps = the rate rounded (refused where far from an integer); the camera
                           with its mount in features.observation.image.info, the robot in
                           features.action.info, the true rate in features.timestamp.info
    DIR/meta/stats.json, tasks.parquet, episodes/chunk-000/file-000.parquet
    DIR/meta/exaug.json    the shard's attributes, as info.json above
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import click
import numpy as np

from exaug.pipeline.cliutil import handle_errors, overwrite_option, workers_option
from exaug.pipeline.errors import StoreError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import Field, ManifestError, check_name, stored_name
from exaug.pipeline.runner import Input, PartResult, Stage, run_stage, summary_table
from exaug.pipeline.stores import ShardStore
from exaug.stages import export_formats as fmt
from exaug.stages import export_lerobot as lr

FORMATS = ("webdataset", "gnm", "zarr2", "lerobot")
#: The per-frame series every format carries (webdataset: one .npy each), in order.
WDS_SERIES = ("time", "pose", "vel", "cmd", "collision")
#: Image-like arrays of the zarr2 export, written by partitions; the rest is written by finalize.
ZARR2_FRAMES = ("image", "valid")
#: Frames per zarr2 partition: whole chunks, about this many frames.
ZARR2_BLOCK_FRAMES = 256


class ExportStage(Stage):
    """Shard store -> webdataset tars, GNM trajectory folders, a Zarr format 2 copy or a LeRobot dataset
    (module docstring)."""

    name = "export"
    version = "2"
    PARAMS = {
        "format": Field("choice", default="webdataset", choices=FORMATS),
        "frames_per_tar": Field("int", default=0),  # 0: min(1000, ceil(N / 8))
        "jpeg_quality": Field("int", default=95),
        "crop": Field("str", default=""),  # gnm: "W:H" centre crop
        "pad": Field("str", default=""),  # gnm: "W:H" centre pad
        "cloud_points": Field("int", default=0),  # webdataset, lerobot: 0 = the shard's largest cloud
        "dataset_name": Field("str", default=""),  # gnm: ViNT's dataset name (default <dataset>_<camera>)
    }

    def _store(self) -> ShardStore:
        return ShardStore(self.inputs["shard"].path)

    def _tag(self, store: ShardStore) -> tuple[str, str]:
        """(dataset, camera): the shard's names, which become tar names, sample keys and ViNT's config
        keys, so they pass the manifest's name rule (a store's attributes are untrusted)."""
        return (stored_name(store.attrs, "dataset", store.path, "dataset"),
                stored_name(store.attrs, "camera_name", store.path, "camera"))

    def _window(self, w: int, h: int):
        """The gnm images' crop / pad window (x0, y0, w, h), or None."""
        crop, pad = self.params["crop"], self.params["pad"]
        if crop and pad:
            raise ManifestError("exaug export", "--crop/--pad", "one of them, not both")
        if (crop or pad) and self.params["format"] != "gnm":
            raise ManifestError("exaug export", "--crop/--pad", "--format gnm (they fit ViNT's 4:3 crop)")
        if crop:
            return fmt.fit_aspect(w, h, fmt.parse_aspect(crop, "--crop"), "crop")
        if pad:
            return fmt.fit_aspect(w, h, fmt.parse_aspect(pad, "--pad"), "pad")
        return None

    def _frames_per_tar(self, store: ShardStore) -> int:
        n = int(self.params["frames_per_tar"])
        return n if n > 0 else fmt.default_frames_per_tar(store.n_frames)

    def _zarr2_chunk_frames(self, store: ShardStore) -> int:
        frame_bytes = int(np.prod(store.data["image"].shape[1:]))
        return fmt.zarr2_chunk_frames(frame_bytes, store.n_frames)

    def _zarr2_block(self, store: ShardStore) -> int:
        cf = self._zarr2_chunk_frames(store)
        return cf * max(1, ZARR2_BLOCK_FRAMES // cf)

    def _cloud_size(self, store: ShardStore) -> int:
        n = int(self.params["cloud_points"])
        counts = np.diff(store.cloud_offsets)
        return n if n > 0 else max(1, int(counts.max()) if len(counts) else 1)

    def partitions(self):
        store = self._store()
        h, w = store.data["image"].shape[1:3]
        self._window(w, h)  # a bad --crop / --pad is refused before any work
        self._tag(store)  # and so is a shard whose names would leave --out or break a config line
        if self.params["format"] == "gnm":
            return [f"episode-{e:05d}" for e in range(store.n_episodes)]
        if self.params["format"] == "lerobot":
            lr.need_pyarrow()
            self._lerobot_fps(store)  # a rate far from an integer is refused before any work
            # the key holds the file's episodes: a worker does not recompute the grouping
            return [f"file-{i:06d}-episodes-{e0:06d}-{e1:06d}" for i, (e0, e1) in enumerate(self._lerobot_groups(store))]
        n = store.n_frames
        step = self._frames_per_tar(store) if self.params["format"] == "webdataset" else self._zarr2_block(store)
        return [f"block-{i:06d}" for i in range((n + step - 1) // step)]

    def process(self, key, work):
        store = self._store()
        dataset, camera = self._tag(store)
        index = int(key.split("-")[1])
        if self.params["format"] == "gnm":
            return self._process_gnm(store, index, work, dataset, camera)
        if self.params["format"] == "zarr2":
            return self._process_zarr2(store, index, work)
        if self.params["format"] == "lerobot":
            e0, e1 = (int(x) for x in key.split("-")[3:5])
            return self._process_lerobot(store, index, e0, e1, work)
        return self._process_wds(store, index, work, dataset, camera)

    # ------------------------------------------------------------------ webdataset

    def _process_wds(self, store, block, work, dataset, camera):
        step = self._frames_per_tar(store)
        size = self._cloud_size(store)
        a, b = block * step, min(store.n_frames, (block + 1) * step)
        episodes = store.episode_of(np.arange(a, b))
        d = store.data
        series = {k: np.asarray(d[k][a:b]) for k in WDS_SERIES}
        source_frame = np.asarray(d["source_frame"][a:b])
        name = f"{dataset}-{camera}-{block:06d}.tar"
        with open(work / name, "wb") as fh, fmt.TarSink(fh, work / name) as sink:
            for i in range(a, b):
                e = int(episodes[i - a])
                start, _ = store.episode_bounds(e)
                pts, w = store.cloud(i)
                cloud, n_pts = fmt.padded_cloud(pts, w, size)
                ident = {"dataset": dataset, "camera": camera, "episode": e, "frame": i - start,
                         "source_frame": int(source_frame[i - a])}
                sink.write(fmt.wds_sample(fmt.wds_key(dataset, camera, e, i - start), store.image(i),
                                          store.valid(i), {k: v[i - a] for k, v in series.items()},
                                          cloud, n_pts, ident))
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a},
                          extra={"tar": name, "frames": [a, b]})

    # ------------------------------------------------------------------ gnm

    def _process_gnm(self, store, e, work, dataset, camera):
        a, b = store.episode_bounds(e)
        folder = work / fmt.trajectory_names(store.attrs, store.n_episodes, dataset, camera)[e]
        folder.mkdir()
        q = int(self.params["jpeg_quality"])
        h, w = store.data["image"].shape[1:3]
        window = self._window(w, h)
        for i in range(a, b):
            img = store.image(i)
            if window is not None:
                img = fmt.apply_window(img, window)
            (folder / f"{i - a}.jpg").write_bytes(fmt.encode_jpeg(img, q))
        pose = np.asarray(store.data["pose"][a:b], dtype=np.float64)
        with open(folder / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": pose[:, :2].copy(), "yaw": pose[:, 2].copy()}, fh, protocol=4)
        steps = np.linalg.norm(np.diff(pose[:, :2], axis=0), axis=1)
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a},
                          extra={"distance": float(steps.sum()), "steps": int(len(steps))})

    def vint_name(self, store: ShardStore) -> str:
        """ViNT's dataset name for this export: ``--dataset-name`` or ``<dataset>_<camera>``."""
        dataset, camera = self._tag(store)
        return self.params["dataset_name"] or f"{dataset}_{camera}"

    # ------------------------------------------------------------------ zarr2

    def _zarr2_root(self, path: Path):
        import zarr  # lazy: loads zarr (only the zarr2 export needs it)

        return zarr.open_group(str(path), mode="w", zarr_format=2)

    def _zarr2_frame_array(self, root, store: ShardStore, key: str):
        src = store.data[key]
        return fmt.zarr2_array(root, f"data/{key}", src.shape, src.dtype, self._zarr2_chunk_frames(store))

    def _process_zarr2(self, store, block, work):
        # Each partition writes whole chunks of rows [a, b) of the image-like arrays into a
        # private copy of the array; finalize moves the chunk files into the one store.
        step = self._zarr2_block(store)
        a, b = block * step, min(store.n_frames, (block + 1) * step)
        root = self._zarr2_root(work / "store")
        for key in ZARR2_FRAMES:
            self._zarr2_frame_array(root, store, key)[a:b] = np.asarray(store.data[key][a:b])
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a})

    def _finalize_zarr2(self, store: ShardStore, parts, final: Path) -> int:
        root = self._zarr2_root(final)
        for key in ZARR2_FRAMES:
            self._zarr2_frame_array(root, store, key)
            for part in parts.values():
                for f in sorted((part / "store" / "data" / key).iterdir()):
                    if not f.name.startswith("."):  # the chunks, not the part's own .zarray
                        shutil.move(str(f), final / "data" / key / f.name)
        keys = sorted(store.data.keys())
        for key in keys:
            if key in ZARR2_FRAMES:
                continue
            src = np.asarray(store.data[key][:])
            fmt.zarr2_array(root, f"data/{key}", src.shape, src.dtype, fmt.ZARR2_SERIES_CHUNK)[...] = src
        ends = np.asarray(store.episode_ends, np.int64)
        fmt.zarr2_array(root, "meta/episode_ends", ends.shape, np.int64, max(len(ends), 1))[...] = ends
        for key in ("points", "weights", "offsets"):
            src = store.clouds[key]
            dst = fmt.zarr2_array(root, f"clouds/{key}", src.shape, src.dtype, fmt.ZARR2_SERIES_CHUNK)
            for s in range(0, src.shape[0], fmt.ZARR2_SERIES_CHUNK):
                dst[s:s + fmt.ZARR2_SERIES_CHUNK] = np.asarray(src[s:s + fmt.ZARR2_SERIES_CHUNK])
        root.attrs.update(json.loads(json.dumps({**store.attrs, "zarr_format": 2}, sort_keys=True)))
        return len(keys)

    # ------------------------------------------------------------------ lerobot

    def _episode_lengths(self, store: ShardStore) -> np.ndarray:
        return np.diff(np.concatenate([[0], np.asarray(store.episode_ends, np.int64)]))

    def _lerobot_fps(self, store: ShardStore) -> int:
        lengths = self._episode_lengths(store)
        if not store.n_frames:
            raise StoreError(f"{store.path}: no frames: a LeRobot dataset needs at least one episode")
        return lr.lerobot_fps(store.attrs.get("rate"), store.path, int(lengths.max()) if len(lengths) else 1)

    def _lerobot_groups(self, store: ShardStore) -> list[tuple[int, int]]:
        """Episodes [e0, e1) of each data file (one partition each)."""
        h, w = store.data["image"].shape[1:3]
        return lr.file_groups(self._episode_lengths(store), lr.frame_bytes(h, w, self._cloud_size(store)))

    def _lerobot_features(self, store: ShardStore) -> dict:
        _dataset, camera = self._tag(store)
        h, w = store.data["image"].shape[1:3]
        return lr.features(h, w, self._cloud_size(store), store.attrs.get("camera"), camera,
                           store.attrs.get("robot") or {}, float(store.attrs["rate"]))

    def _lerobot_series(self, store: ShardStore, a: int, b: int) -> dict:
        """Every per-frame feature of frames [a, b) but the image, the mask and the cloud, as stored."""
        d = store.data
        cmd = np.asarray(d["cmd"][a:b], np.float64)
        known: np.ndarray = np.asarray(np.isfinite(cmd).all(axis=1))
        time = np.asarray(d["time"][a:b], np.float64)
        episode = np.asarray(store.episode_of(np.arange(a, b)), np.int64)
        starts = np.concatenate([[0], np.asarray(store.episode_ends, np.int64)])[episode]
        assert len(starts) == 0 or starts[0] == a, "frames [a, b) start an episode"
        t0 = time[starts - a]
        counts = np.diff(store.cloud_offsets[a:b + 1])
        return {
            "observation.state": np.asarray(d["pose"][a:b]).astype(np.float32),
            "action": np.asarray(d["vel"][a:b]).astype(np.float32),
            "exaug.cmd": np.where(known[:, None], cmd, 0.0).astype(np.float32),
            "exaug.cmd_known": known,
            "exaug.cloud_n": np.minimum(counts, self._cloud_size(store)).astype(np.int64),
            "exaug.collision": np.asarray(d["collision"][a:b], bool),
            "exaug.source_frame": np.asarray(d["source_frame"][a:b], np.int64),
            "timestamp": (time - t0).astype(np.float32),
            "frame_index": np.arange(a, b, dtype=np.int64) - starts,
            "episode_index": episode,
            "index": np.arange(a, b, dtype=np.int64),
            "task_index": np.zeros(b - a, np.int64),
        }

    def _process_lerobot(self, store, number, e0, e1, work):
        feats = self._lerobot_features(store)
        sch = lr.schema(feats)
        size = self._cloud_size(store)
        path = work / lr.file_path(lr.DATA_PATH, number)
        path.parent.mkdir(parents=True)
        hists, frames = [], 0
        with lr.parquet_writer(path, sch) as writer:
            for e in range(e0, e1):
                a, b = store.episode_bounds(e)
                images = np.asarray(store.data["image"][a:b])
                # the episode's clouds in one read (a read per frame cost 60 ms of zarr's machinery)
                off = store.cloud_offsets[a:b + 1]
                pts = np.asarray(store.clouds["points"][off[0]:off[-1]])
                wts = np.asarray(store.clouds["weights"][off[0]:off[-1]])
                cloud = np.zeros((b - a, size, 4), np.float32)
                for i in range(b - a):
                    lo, hi = off[i] - off[0], off[i + 1] - off[0]
                    cloud[i] = fmt.padded_cloud(pts[lo:hi], wts[lo:hi], size)[0]
                cols = {lr.IMAGE: [fmt.encode_png(img) for img in images],
                        "exaug.valid": np.asarray(store.data["valid"][a:b], bool), "exaug.cloud": cloud,
                        **self._lerobot_series(store, a, b)}
                writer.write_table(lr.episode_table(sch, feats, cols), row_group_size=max(b - a, 1))
                hists.append(lr.channel_histograms(images).tolist())
                frames += b - a
        return PartResult(counts={"frames_in": frames, "frames_out": frames},
                          extra={"file": number, "episodes": [e0, e1], "histograms": hists})

    def _finalize_lerobot(self, store: ShardStore, results, parts, final: Path) -> int:
        for part in parts.values():
            for f in sorted((part / "data").rglob("*.parquet")):
                dst = final / f.relative_to(part)
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.move(str(f), dst)
        dataset, camera = self._tag(store)
        feats = self._lerobot_features(store)
        fps = self._lerobot_fps(store)
        task = lr.task_text(dataset, camera)
        series = self._lerobot_series(store, 0, store.n_frames)
        stat_keys = [k for k in feats if k not in lr.NO_STATS]
        hist_of, file_of = {}, {}
        for r in results.values():
            e0, e1 = r.extra["episodes"]
            for e, h in zip(range(e0, e1), r.extra["histograms"]):
                hist_of[e], file_of[e] = np.asarray(h, np.int64), int(r.extra["file"])

        def stats(a, b, hist):
            return {k: lr.image_stats(hist, b - a) if k == lr.IMAGE else lr.vector_stats(series[k][a:b])
                    for k in stat_keys}

        rows = []
        for e in range(store.n_episodes):
            a, b = store.episode_bounds(e)
            n = file_of[e]
            row = {"episode_index": e, "tasks": [task], "length": b - a,
                   "data/chunk_index": n // lr.CHUNKS_SIZE, "data/file_index": n % lr.CHUNKS_SIZE,
                   "dataset_from_index": a, "dataset_to_index": b}
            for key, st in lr.stats_json(stats(a, b, hist_of[e])).items():
                row.update({f"stats/{key}/{s}": v for s, v in st.items()})
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
            rows.append(row)
        episodes = final / lr.file_path(lr.EPISODES_PATH, 0)
        episodes.parent.mkdir(parents=True)
        lr.write_episodes(episodes, rows)
        lr.write_tasks(final / "meta" / "tasks.parquet", [task])
        total = stats(0, store.n_frames, sum(hist_of.values()))
        (final / "meta" / "stats.json").write_text(json.dumps(lr.stats_json(total), indent=4) + "\n")
        robot = store.attrs.get("robot") or {}
        info = {"codebase_version": lr.CODEBASE_VERSION, "fps": fps, "features": feats,
                "total_episodes": store.n_episodes, "total_frames": store.n_frames, "total_tasks": 1,
                "chunks_size": lr.CHUNKS_SIZE, "data_files_size_in_mb": lr.DATA_FILE_MB,
                "video_files_size_in_mb": lr.VIDEO_FILE_MB,
                "data_path": lr.DATA_PATH, "video_path": None,
                "robot_type": robot.get("name"), "splits": {"train": f"0:{store.n_episodes}"}}
        (final / "meta" / "info.json").write_text(json.dumps(info, indent=4, default=_jsonable) + "\n")
        exaug_info = self._info(store, lerobot={"fps": fps, "rate": store.attrs.get("rate"), "task": task,
                                                "cloud_points": self._cloud_size(store),
                                                "files": sorted(set(file_of.values()))})
        (final / "meta" / "exaug.json").write_text(
            json.dumps(exaug_info, sort_keys=True, indent=1, default=_jsonable) + "\n")
        return len(results)

    # ------------------------------------------------------------------ finalize

    def _info(self, store: ShardStore, **extra) -> dict:
        """info.json: the shard's attributes and episode ends, what was exported, how."""
        return {"shard": dict(store.attrs), "episode_ends": store.episode_ends.tolist(),
                "n_frames": store.n_frames, "n_episodes": store.n_episodes,
                "export": {"format": self.params["format"], "stage_version": self.version}, **extra}

    def finalize(self, results, parts, final):
        store = self._store()
        if self.params["format"] == "zarr2":
            return {"arrays": self._finalize_zarr2(store, parts, final)}
        if self.params["format"] == "lerobot":
            return {"files": self._finalize_lerobot(store, results, parts, final)}
        names = []
        for d in parts.values():
            for p in sorted(d.iterdir()):
                if p.name.startswith("_"):
                    continue
                shutil.move(str(p), final / p.name)
                names.append(p.name)
        dataset, camera = self._tag(store)
        if self.params["format"] == "gnm":
            (final / "traj_names.txt").write_text("".join(n + "\n" for n in names))
            dist = sum(r.extra.get("distance", 0.0) for r in results.values())
            steps = sum(r.extra.get("steps", 0) for r in results.values())
            spacing = dist / steps if steps else 0.0
            name = self.vint_name(store)
            data_cfg, train_cfg = fmt.vint_blocks(name, spacing, os.path.abspath(self.out))
            (final / "data_config.yaml").write_text(data_cfg)
            (final / "vint_datasets.yaml").write_text("datasets:\n" + train_cfg)
            h, w = store.data["image"].shape[1:3]
            window = self._window(w, h)
            cam = store.attrs.get("camera")
            if cam and window is not None:
                from exaug.pipeline.cameras import Camera  # lazy: loads torch

                cam = Camera.from_manifest(cam).crop(*window).to_manifest()
            info = self._info(store, vint={"dataset_name": name, "metric_waypoint_spacing": spacing,
                                           "window": list(window) if window else None},
                              camera=cam, trajectories=names)
        else:
            size = self._cloud_size(store)
            tars = [{"name": r.extra["tar"], "frames": r.extra["frames"]}
                    for _k, r in sorted(results.items())]
            info = self._info(store, tars=tars, cloud_points=size, fields={
                "png": "(h, w, 3) uint8 RGB", "valid.npy": "(h, w) bool",
                "time.npy": "() float64 s", "pose.npy": "(3,) float64 [x, y, yaw] m, rad",
                "vel.npy": "(2,) float64 [v, w] m/s, rad/s", "cmd.npy": "(2,) float64 [v, w], NaN unknown",
                "collision.npy": "() bool",
                "cloud.npy": f"({size}, 4) float32 [x, y, z, w] robot frame m, m^2; rows >= cloud_n are 0",
                "cloud_n.npy": "() int64", "json": "dataset, camera, episode, frame, source_frame"})
        (final / "info.json").write_text(json.dumps(info, sort_keys=True, indent=1, default=_jsonable) + "\n")
        return {"files": len(names)}


def _jsonable(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


@click.command("export")
@click.option("--shard", "shard", required=True, type=click.Path(exists=True, file_okay=False),
              help="A shard store (exaug.shard/1).")
@click.option("--format", "out_format", type=click.Choice(FORMATS), default="webdataset", show_default=True,
              help="webdataset tars, GNM/ViNT trajectory folders, diffusion_policy's zarr 2 ReplayBuffer, "
                   "or a LeRobot v3.0 dataset (needs pyarrow: exaug[lerobot]).")
@click.option("--out", required=True, type=click.Path(file_okay=False))
@click.option("--frames-per-tar", type=int, default=0, show_default=True,
              help="webdataset: frames per tar (0: min(1000, ceil(frames / 8)), so several workers get data).")
@click.option("--cloud-points", type=int, default=0, show_default=True,
              help="webdataset, lerobot: rows of every padded cloud (0: the shard's largest cloud; larger clouds "
                   "are thinned).")
@click.option("--crop", default="", metavar="W:H", help="gnm: centre-crop the images to W:H (ViNT crops to 4:3).")
@click.option("--pad", default="", metavar="W:H",
              help="gnm: pad the images with black to W:H, so ViNT's 4:3 centre crop keeps every pixel.")
@click.option("--dataset-name", default="", help="gnm: the dataset name in ViNT's configs (default <dataset>_<camera>).")
@workers_option
@overwrite_option
@handle_errors
def export_cmd(shard, out_format, out, frames_per_tar, cloud_points, crop, pad, dataset_name, workers, overwrite):
    """Export a shard store for external trainers (see stages/export.py for each layout)."""
    store = ShardStore(shard)  # refuses unfinished / foreign stores before any work
    if dataset_name:
        check_name(dataset_name, "exaug export", "--dataset-name")
    stage = ExportStage(Path(out), inputs={"shard": Input.finished_store(shard)},
                        params={"format": out_format, "frames_per_tar": frames_per_tar, "crop": crop, "pad": pad,
                                "cloud_points": cloud_points, "dataset_name": dataset_name})
    stage._tag(store)  # ... and names that would leave --out, before the output's lock and partial folder
    if out_format == "lerobot":
        lr.need_pyarrow()
        stage._lerobot_fps(store)  # ... and a rate LeRobot cannot take
    outcome = run_stage(stage, make_executor(workers), overwrite=overwrite)
    click.echo(summary_table([outcome]))
    click.echo(f"exported {store.n_frames} frames as {out_format} to {os.fspath(out)}")
    if out_format == "lerobot":
        dataset, camera = stage._tag(store)
        click.echo(f"\nLeRobot (a v3.0 dataset: checked with lerobot 0.4.4 and 0.7.1), offline:\n"
                   f"  from lerobot.datasets.lerobot_dataset import LeRobotDataset\n"
                   f"  ds = LeRobotDataset(\"local/{dataset}_{camera}\", root=\"{os.path.abspath(out)}\")")
    if out_format == "gnm":
        out_dir = Path(out)
        name = stage.vint_name(store)
        click.echo(f"\nViNT / NoMaD (visualnav-transformer/train): split with (again after every export: "
                   f"ViNT caches images by path in the split folder)\n"
                   f"  python data_split.py -i {os.path.abspath(out)} -d {name}\n"
                   f"append to vint_train/data/data_config.yaml (after a newline):\n\n"
                   f"{(out_dir / 'data_config.yaml').read_text()}\n"
                   f"and replace the whole datasets: block of config/vint.yaml (or nomad.yaml, gnm.yaml) "
                   f"with (its upstream entries name data you do not have):\n\n"
                   f"{(out_dir / 'vint_datasets.yaml').read_text().split(chr(10), 1)[1]}")
