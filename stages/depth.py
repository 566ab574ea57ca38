"""The ``depth`` stage: per-frame z-depth for an episode store, by a pluggable estimator.

Estimators (``config["estimator"]``):

* ``gt``: truth.  Synthetic worlds: ``data/depth_true`` of the episode store, copied.
  Real KITTI: the velodyne scan of each frame projected into cam2 with the episode
  store's camera (sparse: most pixels NaN; the store says so in ``scale_source`` and
  ``sparse``).  Neither available: a :class:`StageError`.
* ``selfsup``: a checkpoint written by ``exaug depth-train`` (``inputs["checkpoint"]``).
* ``exaug-official``: the ExAug authors' ``encoder.pth`` + ``depth.pth``
  (``inputs["checkpoint"]`` is their folder), see :mod:`exaug.depthnet.official`.

Output ``exaug.depth/1`` (N frames of the episode store, h x w its working size)::

    data/depth        (N, h, w) float16  z-depth, metres, NaN = no depth
    meta/episode_ends (E,) int64         copied from the episode store
    attrs: schema, estimator, metric (bool), scale_source (how metres were
           established), camera (the camera to back-project with: the episode
           store's, or the learned camera averaged over the frames), sparse (bool),
           episodes_fingerprint, dataset, working_size, provenance

A store of two lens images side by side (GS ``lens: both``: a dual-fisheye camera,
``Camera.side_by_side_split``) is estimated lens by lens: the network sees one fisheye
image at a time, as it was trained, and the two depth images are put back side by side,
each z-depth along its own lens's axis (what ``Camera.lens_sign`` says back-projection
expects).  Estimators that calibrate their own camera (Depth360's learned lens: one lens)
are refused for such stores.

Partitions are blocks of ``block`` frames (a multiple of the store's shard size, so
the final store is written shard by shard from the parts in order).
"""

from __future__ import annotations

import os
import pickle
import tempfile
import time
from pathlib import Path

import click
import numpy as np

from exaug.depthnet.metrics import depth_quality, run_pairs
from exaug.pipeline.checkpoints import save_torch
from exaug.pipeline.cliutil import handle_errors, overwrite_option, workers_option
from exaug.pipeline.depth_inputs import frame_partitions
from exaug.pipeline.errors import InputError, StageError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.machine import sgemm_gflops
from exaug.pipeline.manifests import Field
from exaug.pipeline.runner import Input, PartResult, Stage, partition_range, run_stage, summary_table
from exaug.pipeline.stores import (
    DEFAULT_SHARD_FRAMES,
    DEPTH_SCHEMA,
    EPISODES_SCHEMA,
    EpisodeStore,
    PartShards,
    StoreWriter,
)
from exaug.stages.ingest_common import parse_calib

ESTIMATORS = ("gt", "selfsup", "exaug-official")


def _selfsup_scale(cfg: dict, name: str) -> tuple[bool, str]:
    """(metric, how) of a depth-train checkpoint's depth, from its training config.

    Warping with the odometry makes the depth metric by construction; otherwise (the pose
    net, or a residual correction of the odometry) only the pose loss holds the motion, and
    so the depth, to the odometry's metres.
    """
    source, weight = cfg.get("pose_source", "net"), cfg.get("pose_weight", 0)
    if source == "odometry":
        return True, f"depth-train warped with the episodes' metric odometry ({name})"
    if weight <= 0:
        return False, f"none: {name} was trained without the odometry pose loss (pose_source {source})"
    if source == "residual":
        return True, ("depth-train warped with the episodes' metric odometry and a learned correction held "
                      f"to it (pose weight {weight}, {name})")
    return True, f"odometry pose loss during depth-train (weight {weight}, {name})"


#: The network this process loaded last ({"key", "predictor"}): a worker process gets a fresh copy of
#: the stage with every partition, and loading (and fusing, compiling) the network once per process
#: instead of once per partition is what keeps the stage near the network's own speed.
_LOADED: dict = {}


class DepthStage(Stage):
    name = "depth"
    version = "1"
    PARAMS = {
        "batch": Field("int", default=16, check=lambda x: None if x > 0 else f"a positive batch, got {x}"),
        # Horizontal-flip averaging: unset = on for exaug-official (what the released code does),
        # off for selfsup (it doubles the cost for a small gain; learned-camera training flips its inputs).
        "flip": Field("bool"),
        "block": Field("int", default=DEFAULT_SHARD_FRAMES,
                       check=lambda x: None if x > 0 and x % DEFAULT_SHARD_FRAMES == 0
                       else f"a positive multiple of {DEFAULT_SHARD_FRAMES}, got {x}"),
        "kitti_root": Field("str"),  # KITTI dataset/ folder for velodyne truth (default: the store's source)
    }

    def __init__(self, out, inputs=None, params=None, config=None, label=None):
        super().__init__(out, inputs, params, config, label)
        est = self.config.get("estimator", "gt")
        if est not in ESTIMATORS:
            raise StageError(f"{self.label}: unknown depth estimator {est!r}; expected one of {', '.join(ESTIMATORS)}")
        if "episodes" not in self.inputs:
            raise StageError(f"{self.label}: needs an 'episodes' input (an exaug.episodes/1 store)")
        if est != "gt" and "checkpoint" not in self.inputs:
            what = "a depth-train checkpoint (--checkpoint)" if est == "selfsup" else \
                "the folder of the authors' encoder.pth and depth.pth (--weights-dir)"
            raise StageError(f"{self.label}: estimator {est} needs {what}")
        scale = self.config.get("scale")
        if scale is not None and not (isinstance(scale, (int, float)) and scale > 0):
            raise StageError(f"{self.label}: scale must be a positive number, got {scale!r}")
        self.device = "cpu"  # not fingerprinted: where the network runs does not change what it means
        # The loaded network, owned by this stage object and loaded on first use in each process
        # (never pickled: see __getstate__); (key, DepthPredictor) or None.
        self._loaded = None

    def __getstate__(self):
        # The stage travels to pool workers by pickle: a loaded network stays where it was loaded.
        d = dict(self.__dict__)
        d["_loaded"] = None
        return d

    # --- helpers -----------------------------------------------------------

    @property
    def estimator(self) -> str:
        return self.config.get("estimator", "gt")

    @property
    def flip(self) -> bool:
        f = self.params.get("flip")
        return self.estimator == "exaug-official" if f is None else bool(f)

    def _store(self) -> EpisodeStore:
        return EpisodeStore(self.inputs["episodes"].path)

    def _predictor(self):
        from exaug.depthnet.infer import DepthPredictor  # lazy: loads torch
        from exaug.depthnet.official import WeightsError  # lazy: loads torch

        path = Path(self.inputs["checkpoint"].path)
        key = (self.estimator, str(path.resolve()), self.inputs["checkpoint"].fingerprint(), self.flip,
               self.device)
        if (self._loaded is None or self._loaded[0] != key) and _LOADED.get("key") == key:
            # this process loaded it for an earlier partition (each arrives as a fresh copy of the stage)
            self._loaded = (key, _LOADED["predictor"])
        if self._loaded is None or self._loaded[0] != key:
            self._loaded = None
            _LOADED.clear()
            try:
                if self.estimator == "selfsup":
                    p = DepthPredictor.from_checkpoint(path, device=self.device, flip=self.flip)
                else:
                    p = DepthPredictor.from_official(path, device=self.device, flip=self.flip)
            except WeightsError:
                raise
            except (OSError, ValueError, KeyError, RuntimeError) as e:
                raise StageError(f"{path}: cannot load the {self.estimator} depth network: {e}") from None
            self._loaded = (key, p)
            _LOADED.update(key=key, predictor=p)
        return self._loaded[1]

    # --- the contract -------------------------------------------------------

    def partitions(self) -> list[str]:
        return frame_partitions(self, self._store().n_frames, self.params["block"])

    def process(self, key: str, work: Path) -> PartResult:
        es = self._store()
        a, b = partition_range(key)
        if self.estimator == "gt":
            depth, extra = self._truth(es, a, b)
            self._save(work, depth, a, b, es.n_frames)
        else:
            pred = self._predictor()
            if self.estimator == "exaug-official":
                # The released network was trained on masked fisheye images (GS's Theta S).
                pred.mask = None
                if (es.attrs.get("camera") or {}).get("model") == "dual_fisheye":
                    from exaug.depthnet.infer import ellipse_mask  # lazy: loads torch

                    pred.mask = ellipse_mask(pred.height, pred.width).to(pred.device)
            tiles = self._lens_tiles(es)
            out = np.empty((b - a,) + tuple(es.data["rgb"].shape[1:3]), np.float16)
            cams = {"drops": [], "widths": [], "range": [], "offset": []}
            bs = self.params["batch"]
            for i in range(a, b, bs):
                rgb = es.read_frames("rgb", i, min(i + bs, b))  # the shard files' reader, not zarr's per-chunk path
                for u0, u1 in tiles:  # one lens image at a time (the whole frame for one lens)
                    d, cam = pred.predict(rgb[:, :, u0:u1])
                    d = d * float(self.config.get("scale") or 1.0)
                    out[i - a:i - a + len(d), :, u0:u1] = np.clip(d, 0, 65000).astype(np.float16)
                    for k in cams:
                        cams[k].append(cam[k])
            self._save(work, out, a, b, es.n_frames)
            np.savez(work / "camera.npz", **{k: np.concatenate(v) for k, v in cams.items()})
            extra = {}
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a}, extra=extra)

    def _lens_tiles(self, es: EpisodeStore) -> list[tuple[int, int]]:
        """The column ranges [u0, u1) of the frames' lens images: one per lens of a dual fisheye
        whose lenses are side by side (GS lens: both), else the whole frame.  Refuses an estimator
        with a learned (one-lens) camera for two lenses."""
        from exaug.pipeline.cameras import Camera  # lazy: loads torch

        W = int(es.data["rgb"].shape[2])
        cam = es.attrs.get("camera")
        split = Camera.from_manifest(cam).side_by_side_split() if cam and not es.attrs.get("camera_per_episode") \
            else None
        if split is None:
            return [(0, W)]
        if self.estimator == "exaug-official" or self._predictor().checkpoint["config"].get(
                "camera_mode", "learned") == "learned":
            raise StageError(
                f"{self.label}: {es.path} holds two lens images side by side (a dual fisheye, GS lens: both), but "
                f"the {self.estimator} network calibrates its own camera (Depth360's learned lens), one lens, which "
                "cannot back-project both; ingest with lens: front (or rear), or use a depth-train checkpoint "
                "trained with camera_mode calibrated")
        return [(0, split), (split, W)]

    @staticmethod
    def _save(work: Path, depth: np.ndarray, a: int, b: int, n: int) -> None:
        """The partition's depth: the store's zarr shards that lie wholly inside [a, b) encoded here
        (:class:`PartShards`), the rows of the others in ``depth.npy`` for finalize."""
        ps = PartShards(work, a, b, n)
        np.save(work / "depth.npy", ps.encode("data/depth", depth, np.float16))
        ps.close()

    def _truth(self, es: EpisodeStore, a: int, b: int):
        if "depth_true" in es.data:
            d = np.asarray(es.data["depth_true"][a:b]).astype(np.float16)
            if self.config.get("scale"):
                d = (d.astype(np.float32) * float(self.config["scale"])).astype(np.float16)
            return d, {"source": "depth_true"}
        if es.attrs.get("format") == "kitti" or es.attrs.get("dataset") == "kitti":
            root = self.params.get("kitti_root") or _store_source(es)
            if root is None:
                raise StageError(f"{es.path}: KITTI velodyne truth needs the dataset folder; give --kitti-root")
            return velodyne_depth(es, a, b, Path(root)), {"source": "velodyne", "sparse": True}
        raise StageError(
            f"{es.path}: estimator gt needs true depth, but the store has no data/depth_true (synthetic "
            f"worlds ingest it from _truth) and is not KITTI (velodyne); use --estimator selfsup or "
            "exaug-official")

    def finalize(self, results, parts, final: Path) -> dict:
        es = self._store()
        n = es.n_frames
        h, w = es.data["rgb"].shape[1:3]
        attrs = self._attrs(es, results, parts)
        wr = StoreWriter(final, DEPTH_SCHEMA, attrs=attrs)
        ap = wr.appender("data/depth", (n, h, w), np.float16, per_frame=True)
        for pdir in parts.values():  # the shards a partition encoded are linked, its other rows appended
            ap.append_part(pdir, np.load(pdir / "depth.npy"))
        wr.write("meta/episode_ends", es.episode_ends)
        wr.close()
        return {"depth": {k: attrs[k] for k in ("estimator", "metric", "scale_source", "sparse")}}

    def _attrs(self, es: EpisodeStore, results, parts) -> dict:
        est, scale = self.estimator, self.config.get("scale")
        cam = dict(es.attrs.get("camera") or {})
        sparse = False
        if est == "gt":
            sparse = any(r.extra.get("sparse") for r in results.values())
            metric = True
            src = ("KITTI velodyne scans projected into cam2 (sparse: pixels without a lidar return are NaN)"
                   if sparse else "ground truth (data/depth_true of the synthetic world)")
        else:
            if est == "selfsup":
                cfg = self._predictor().checkpoint["config"]
                use_learned = cfg.get("camera_mode", "learned") == "learned"
                metric, src = _selfsup_scale(cfg, Path(self.inputs["checkpoint"].path).name)
            else:
                use_learned = True
                metric = True
                src = "ExAug authors' network, trained with a pose loss against GS/RECON/KITTI odometry"
            if use_learned:
                from exaug.depthnet.camera import learned_camera_manifest  # lazy: loads torch

                z = [np.load(p / "camera.npz") for p in parts.values()]
                mean = {k: np.concatenate([x[k] for x in z]).mean(0) for k in ("drops", "widths", "range", "offset")}
                cam = learned_camera_manifest(mean["drops"], mean["widths"], mean["range"], mean["offset"],
                                              cam.get("width", es.data["rgb"].shape[2]),
                                              cam.get("height", es.data["rgb"].shape[1]),
                                              mount=cam.get("mount"), name=f"learned-{es.attrs.get('dataset')}")
        if scale is not None:
            metric = True
            src = f"user scale x{float(scale):g} applied to: {src}"
        rep = es.stage_report() if (es.path / "_stage.json").is_file() else {}
        return {
            "estimator": est, "metric": bool(metric), "scale_source": src, "camera": cam, "sparse": bool(sparse),
            "episodes_fingerprint": rep.get("fingerprint") or self.inputs["episodes"].fingerprint(),
            "dataset": es.attrs.get("dataset"), "working_size": es.attrs.get("working_size"),
            "provenance": {"stage": "depth", "version": self.version, "estimator": est,
                           "params": self.params, "scale": scale,
                           # relative to the store's folder, like every path in store attributes
                           "checkpoint": os.path.relpath(Path(self.inputs["checkpoint"].path).resolve(),
                                                         self.out.parent.resolve())
                           if "checkpoint" in self.inputs else None},
        }


def read_kitti_calib(path: Path) -> dict[str, np.ndarray]:
    """calib.txt -> {"P2": (3, 4), "Tr": (4, 4), ...}, through the one KITTI calib parser
    (``ingest_common.parse_calib``: P2 and Tr required, finite, P2 invertible)."""

    calib = parse_calib(path, 0, need=("P2", "Tr"), what="a KITTI calib.txt (P0..P3, Tr) for velodyne truth")
    out = {k: v.reshape(3, 4) for k, v in calib.items() if v.size == 12}
    tr = np.eye(4)
    tr[:3] = out["Tr"]
    out["Tr"] = tr
    return out


def velodyne_depth(es: EpisodeStore, a: int, b: int, root: Path) -> np.ndarray:
    """(b - a, h, w) float16 z-depth in cam2 from each frame's velodyne scan (NaN: no return).

    Points go velodyne -> rectified cam0 (Tr) -> cam2 (P2 = K [I | t], so + K^-1 P2[:, 3]),
    and are projected with the episode store's camera (cam2 at the working size, which
    encodes whatever crop and resize ingest applied).  The nearest return wins a pixel.
    """
    h, w = es.data["rgb"].shape[1:3]
    per_episode = bool(es.attrs.get("camera_per_episode"))

    def intrinsics(e: int):
        # KITTI sequences differ in intrinsics; ingest records them per episode when they do.
        cam = es.camera_manifest(e if per_episode else None)
        if cam.get("model") != "pinhole":
            raise StageError(f"{es.path}: velodyne truth needs a pinhole cam2 camera, got {cam.get('model')}")
        return tuple(float(cam[k]) for k in ("fx", "fy", "cx", "cy"))
    episodes = es.attrs.get("episodes") or []
    src_frames = np.asarray(es.data["source_frame"][a:b])
    ep_of = es.episode_of(np.arange(a, b))
    out = np.full((b - a, h, w), np.nan, np.float32)
    calib_cache: dict[str, tuple] = {}
    for i, (e, sf) in enumerate(zip(ep_of, src_frames)):
        seq = Path(root) / episodes[e]["source"]
        if str(seq) not in calib_cache:
            c = read_kitti_calib(seq / "calib.txt")
            K = c["P2"][:, :3]
            T = c["Tr"].copy()
            T[:3, 3] += np.linalg.solve(K, c["P2"][:, 3])
            calib_cache[str(seq)] = T
        T = calib_cache[str(seq)]
        fx, fy, cx, cy = intrinsics(int(e))
        f = seq / "velodyne" / f"{int(sf):06d}.bin"
        if not f.is_file():
            raise InputError(f, "expected the frame's velodyne scan (float32 x, y, z, reflectance rows)", frame=int(sf))
        raw = np.fromfile(f, dtype="<f4")
        if raw.size % 4:
            raise InputError(f, f"expected a multiple of 4 float32 values, got {raw.size}", frame=int(sf))
        pts = raw.reshape(-1, 4)[:, :3].astype(np.float64)
        pc = pts @ T[:3, :3].T + T[:3, 3]
        pc = pc[pc[:, 2] > 0.1]
        u = np.round(fx * pc[:, 0] / pc[:, 2] + cx).astype(np.int64)
        v = np.round(fy * pc[:, 1] / pc[:, 2] + cy).astype(np.int64)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        u, v, z = u[ok], v[ok], pc[ok, 2]
        idx = v * w + u
        order = np.lexsort((z, idx))  # by pixel, nearest first: the first of each pixel wins
        idx, z = idx[order], z[order]
        first = np.ones(len(idx), bool)
        first[1:] = idx[1:] != idx[:-1]
        out[i].reshape(-1)[idx[first]] = z[first]
    return out.astype(np.float16)


def _store_source(es: EpisodeStore) -> str | None:
    prov = es.attrs.get("provenance") or {}
    src = prov.get("source") if isinstance(prov, dict) else None
    if src and not Path(src).is_absolute():
        src = str((es.path.parent / src).resolve())
    return src


def depth_stage(episodes: Path, out: Path, estimator: str, checkpoint: Path | None = None,
                scale: float | None = None, params: dict | None = None, producer=None) -> DepthStage:
    """Build the stage (what ``exaug run``'s plan and the CLI both call)."""
    inputs = {"episodes": Input(Path(episodes), producer)}
    if checkpoint is not None:
        inputs["checkpoint"] = Input(Path(checkpoint))
    return DepthStage(Path(out), inputs, params or {}, {"estimator": estimator, "scale": scale},
                      label=f"depth:{Path(out).parent.name}/{Path(out).name}")


@click.command("depth")
@click.option("--estimator", type=click.Choice(ESTIMATORS), default="gt", show_default=True)
@click.option("--episodes", "episodes", type=click.Path(path_type=Path), required=True,
              help="Episode store (exaug.episodes/1).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Depth store to write.")
@click.option("--checkpoint", type=click.Path(path_type=Path), help="selfsup: a depth-train checkpoint.")
@click.option("--weights-dir", type=click.Path(path_type=Path),
              help="exaug-official: folder with the authors' encoder.pth and depth.pth.")
@click.option("--scale", type=float, help="Multiply depth by this (makes a non-metric estimate metric).")
@click.option("--batch", type=int, default=16, show_default=True)
@click.option("--flip/--no-flip", default=None,
              help="Horizontal-flip averaging (2x the cost). Default: on for exaug-official, off for selfsup.")
@click.option("--kitti-root", type=click.Path(path_type=Path), help="gt on KITTI: the dataset/ folder.")
@click.option("--device", default="auto", show_default=True, help="cpu, cuda, or auto.")
@workers_option
@click.option("--on-error", type=click.Choice(["fail", "skip"]), default="fail", show_default=True)
@overwrite_option
def depth_cmd(estimator, episodes, out, checkpoint, weights_dir, scale, batch, flip, kitti_root, device,
              workers, on_error, overwrite):
    """Estimate z-depth for every frame of an episode store."""
    @handle_errors
    def run():
        if checkpoint is not None and weights_dir is not None:
            raise StageError("give --checkpoint (selfsup) or --weights-dir (exaug-official), not both")
        ck = checkpoint if estimator == "selfsup" else weights_dir if estimator == "exaug-official" else None
        if estimator != "gt" and ck is None:
            raise StageError(f"--estimator {estimator} needs "
                             + ("--checkpoint" if estimator == "selfsup" else "--weights-dir"))
        if ck is not None and not Path(ck).exists():
            raise StageError(f"{ck}: does not exist")
        params = {"batch": batch}
        if flip is not None:
            params["flip"] = flip
        if kitti_root is not None:
            params["kitti_root"] = str(kitti_root)
        stage = depth_stage(episodes, out, estimator, ck, scale, params)
        from exaug.pipeline.devices import resolve_device  # torch: only once the command runs

        stage.device = str(resolve_device(device))
        outcome = run_stage(stage, make_executor(workers), on_error=on_error, overwrite=overwrite)
        click.echo(summary_table([outcome]))
        d = outcome.report.get("depth", {})
        click.echo(f"metric: {d.get('metric')}  scale: {d.get('scale_source')}")

    run()


def stage_bench(batch: int = 16, frames: int = 32, rounds: int = 3, arch: str = "resnet18",
                threads: int | None = None) -> dict:
    """The depth stage against its network and this machine's sgemm, in the same rounds.

    A store of ``frames`` frames (416x128, random) and a selfsup checkpoint of ``arch`` (random
    weights; ``resnet18`` is the official layout); per round, at ``threads`` threads (default: what
    a worker of the default two-worker pool gets, ``cores // 2``, as the executors set it): the stage's whole
    partition (a fresh copy of the stage, as a worker gets it: read the frames, infer at the stage's
    ``batch``, write the part and its shard) and the same network on the same frames alone
    (``predict`` per batch), in alternating order, then a 2048^2 sgemm (:func:`exaug.pipeline.machine.sgemm_gflops`).
    Ratios are taken round by round, then their median (a shared machine's speed moves by more than
    they differ between rounds).  Figures: ``depth_stage_fps``, ``depth_network_fps``,
    ``depth_stage_vs_network``, ``depth_infer_gflops``, ``depth_sgemm_gflops``,
    ``depth_infer_vs_sgemm`` (the network's GFLOP/s: 2 x its multiply-accumulates per frame)."""
    import torch  # lazy: the stage's module loads no torch

    from exaug.depthnet.bench import conv_gmacs  # lazy: loads torch
    from exaug.depthnet.decoder import DepthDecoderLearnedCamera  # lazy: loads torch
    from exaug.depthnet.infer import _Net  # lazy: loads torch
    from exaug.depthnet.resnet import ResnetEncoder, arch_width  # lazy: loads torch

    torch.manual_seed(0)
    wm = arch_width(arch)
    enc = ResnetEncoder(18, width_mult=wm)
    dec = DepthDecoderLearnedCamera(enc.num_ch_enc, [0, 1, 2, 3], 16, width_mult=wm)
    gflop = 2 * conv_gmacs(_Net(enc, dec).eval(), torch.rand(1, 3, 128, 416))
    threads = int(threads or max(1, (os.cpu_count() or 2) // 2))
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _stage_bench((enc, dec, gflop, threads), batch, frames, rounds, arch)
    finally:
        torch.set_num_threads(before)


def _stage_bench(setup, batch: int, frames: int, rounds: int, arch: str) -> dict:
    enc, dec, gflop, threads = setup
    rgb = np.random.default_rng(0).integers(0, 255, (frames, 128, 416, 3), dtype=np.uint8)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        wr = StoreWriter(tmp / "ep.zarr", EPISODES_SCHEMA, attrs={"dataset": "bench"})
        wr.appender("data/rgb", rgb.shape, np.uint8).append(rgb)
        wr.write("meta/episode_ends", np.array([frames], np.int64))
        wr.close()
        (tmp / "ep.zarr" / "_stage.json").write_text("{}")
        cfg = {"arch": arch, "width": 416, "height": 128, "scales": [0, 1, 2, 3], "num_bins": 16,
               "min_depth": 0.1, "max_depth": 100.0, "camera_mode": "calibrated"}
        save_torch({"format": "exaug.depth-checkpoint/1", "config": cfg, "encoder": enc.state_dict(),
                    "decoder": dec.state_dict()}, tmp / "model.pt")
        stage = depth_stage(tmp / "ep.zarr", tmp / "depth.zarr", "selfsup", tmp / "model.pt", params={"batch": batch})
        key = f"frames-0000000-{frames:07d}"
        blob = pickle.dumps(stage)
        rows = []

        def run_stage_once(r):
            work = tmp / f"work-{r}"
            work.mkdir()
            st = pickle.loads(blob)
            t0 = time.perf_counter()
            st.process(key, work)
            return time.perf_counter() - t0, st._predictor()

        def run_network(pred):
            t0 = time.perf_counter()
            for i in range(0, frames, batch):
                pred.predict(rgb[i:i + batch])
            return time.perf_counter() - t0

        pred = None
        for r in range(rounds + 1):  # round 0 loads the network in this process: a warm-up
            if r % 2 or pred is None:  # the order alternates, so that a drift of the machine's speed cancels
                t_stage, pred = run_stage_once(r)
                t_net = run_network(pred)
            else:
                t_net = run_network(pred)
                t_stage, pred = run_stage_once(r)
            sg = sgemm_gflops(threads)
            if r:
                rows.append((frames / t_stage, frames / t_net, sg))
    st_fps, net_fps, sg = (float(np.median([x[k] for x in rows])) for k in range(3))
    return {
        "depth_stage_arch": arch, "depth_stage_batch": batch, "depth_stage_threads": threads,
        "depth_stage_frames": frames, "depth_gflop_per_frame": round(gflop, 2),
        "depth_stage_fps": round(st_fps, 2), "depth_network_fps": round(net_fps, 2),
        "depth_stage_vs_network": round(float(np.median([a / b for a, b, _ in rows])), 3),
        "depth_infer_gflops": round(net_fps * gflop, 1), "depth_sgemm_gflops": round(sg, 1),
        "depth_infer_vs_sgemm": round(float(np.median([b * gflop / c for _, b, c in rows])), 3),
    }


def bench(run_out: str | Path = "out/demo", **kw) -> dict:
    """Depth speed figures for ``make bench`` (see :func:`exaug.depthnet.bench.bench`), the stage
    against its network and the machine's sgemm (:func:`stage_bench`), and the quality table of the
    run's estimated depth against truth (held-out episodes) when a finished ``make demo`` left it
    estimated-depth stores."""
    from exaug.depthnet.bench import bench as _bench  # lazy: loads torch

    out = _bench(**kw)
    out.update(stage_bench())
    pairs = run_pairs(run_out)
    if pairs:
        q = depth_quality(pairs)
        out["tables"] = {"quality": q["markdown"]}
        for label, res in q["results"].items():
            for kind in ("metric", "median"):
                for k in ("abs_rel", "a1"):
                    if res.get(kind):
                        out[f"quality_{label.replace('/', '_')}_{kind}_{k}"] = round(res[kind][k], 3)
    return out


__all__ = ["bench", "DepthStage", "depth_cmd", "depth_stage", "ESTIMATORS", "InputError"]
