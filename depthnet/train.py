"""``depth-train``: monodepth2-style self-supervised depth + pose, with ExAug's additions.

Per step, for a batch of target frames t with neighbours t-1, t+1 (same episode):

* depth network (ResNet-18 encoder, multi-scale disparity decoder, learned-camera
  head) on frame t; pose network on the pairs (t-1, t) and (t, t+1);
* each source frame is warped into t through the predicted depth, camera and pose;
  loss = per-pixel minimum of 0.85 SSIM + 0.15 L1 over the sources, auto-masked
  against the unwarped sources, + 1e-3 edge-aware smoothness / 2^scale, averaged
  over scales 0..3.  ``photo_res="full"`` (monodepth2's default) upsamples every
  scale's disparity to the input size; ``"native"`` (monodepth v1 style) computes
  scale s at H/2^s x W/2^s against area-downsampled images and a resized camera:
  the element-wise geometry and SSIM, which dominate a CPU step, shrink by
  1 + 1/4 + 1/16 + 1/64 against 4 full-size passes;
* + ``pose_weight`` x L1 between predicted and odometry camera motions (planar
  relative pose of ``data/pose`` through the camera mount): this is what makes the
  depth metric;
* the warp's motion (``pose_source``): ``net`` the pose net's (above, monodepth2 +
  ExAug's pose loss); ``odometry`` the odometry itself (no pose net); ``residual`` the
  odometry composed with a pose-net correction that starts at identity (terrain heave
  and pitch that planar odometry lacks), held to the odometry by the pose loss;
* a batch mixes the stores (each sample picks one in proportion to its triplets), and
  ``target_baseline`` sets each store's neighbour stride from its odometry step;
* camera: ``learned`` (Depth360 head, per image) or ``calibrated`` (the episode
  store's camera, fixed).

Checkpoints (``OUT/checkpoint.pt``) hold the networks, the optimiser, the step and
the full config; ``--resume`` continues from one.  ``OUT/model.pt`` is the same run
exported for inference only (depth encoder + decoder in float16, config, no optimiser
or pose net): what ``exaug depth --estimator selfsup`` needs and what may be shipped.
``OUT/log.jsonl`` gets one line per logged step and per validation (metrics of :mod:`exaug.depthnet.metrics` on the
held-out episodes' ``data/depth_true``).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from exaug.depthnet.camera import FixedCamera, LearnedCamera, odometry_camera_motion
from exaug.depthnet.decoder import DepthDecoderLearnedCamera, disp_to_depth
from exaug.depthnet.losses import identity_error, min_reprojection_loss, pose_loss, reproject, smoothness_loss
from exaug.depthnet.metrics import DepthEvaluator, episode_splits
from exaug.depthnet.posenet import PoseNet
from exaug.depthnet.resnet import ARCHS, ResnetEncoder, arch_width
from exaug.pipeline.cameras import Camera
from exaug.pipeline.checkpoints import load_torch, save_torch
from exaug.pipeline.errors import StageError

CHECKPOINT = "checkpoint.pt"
MODEL = "model.pt"
LOG = "log.jsonl"
POSE_SOURCES = ("net", "odometry", "residual")
#: What a resumed run may change: its length and its logging.
RESUMABLE = ("steps", "epochs", "log_every", "val_every", "checkpoint_every", "val_frames")

#: Named training set-ups.  ``demo``: the small architecture on more worlds of the embedded
#: generators (``out/depth_train/episodes/{gs,recon,kitti}.zarr``, manifests/runs/depth_train.yaml),
#: calibrated cameras, per-scale native-resolution losses, odometry + learned correction as
#: the warp's motion, mixed-dataset batches: about 30 min on 2 CPU cores, a <= 20 MB ``model.pt``.
PRESETS = {
    "demo": {"arch": "small", "photo_res": "native", "camera_mode": "calibrated", "batch": 4, "lr": 3e-4,
             "lr_decay_at": 0.8, "init_depth": 5.0, "pose_source": "residual", "pose_weight": 0.1,
             "target_baseline": 0.3,
             "steps": 2000, "seed": 0, "val_every": 250, "log_every": 10, "checkpoint_every": 100},
}
PRESET_EPISODES = {"demo": ["out/depth_train/episodes/gs.zarr", "out/depth_train/episodes/recon.zarr",
                            "out/depth_train/episodes/kitti.zarr"]}


@dataclass
class TrainConfig:
    """Everything a run depends on; stored in every checkpoint."""

    episodes: list[str] = field(default_factory=list)  # episode store paths
    arch: str = "resnet18"  # resnet18 (monodepth2 / the official layout) | small (half width)
    photo_res: str = "full"  # full: every scale at the input size | native: scale s at 1/2^s
    pose_t_init: bool = True  # start the pose net's translation at the odometry's median step
    pose_t_scale: float = 1.0  # translation output scale (monodepth2: 0.01, too slow for metric steps)
    init_depth: float = 0.0  # > 0: start every disparity head at this depth (m); 0: monodepth2 (~0.2 m)
    width: int = 416
    height: int = 128
    scales: list[int] = field(default_factory=lambda: [0, 1, 2, 3])
    num_bins: int = 16
    min_depth: float = 0.1
    max_depth: float = 100.0
    frame_stride: int = 1  # neighbours are t - stride, t + stride
    # > 0: per store, the stride whose median odometry step is nearest this baseline (m), so slow
    # robots (GS: 0.12 m/frame) still give the warp parallax; frame_stride is then a minimum.
    target_baseline: float = 0.0
    # net: warp with the pose net's motion (monodepth2; the odometry only enters the pose loss);
    # odometry: warp with the episodes' planar odometry (metric by construction, no pose net;
    # right on flat ground with accurate odometry); residual: odometry composed with a pose-net
    # correction that starts at identity, for what planar odometry misses (terrain heave and
    # pitch: RECON's off-road paths), held near the odometry by the pose loss.
    pose_source: str = "net"
    batch: int = 8
    lr: float = 1e-4
    lr_decay_at: float = 0.0  # > 0: lr x 0.1 from this fraction of the run's steps on (monodepth2: 15/20)
    steps: int = 0  # 0: use epochs
    epochs: int = 1
    pose_weight: float = 1.0
    pose_rot_weight: float = 1.0
    smooth_weight: float = 1e-3
    camera_mode: str = "learned"  # learned | calibrated
    automask: bool = True
    flip_aug: bool = True  # learned camera only: a flip mirrors the odometry too
    color_aug: bool = True
    seed: int = 0
    log_every: int = 10
    val_every: int = 0  # steps; 0: at the end only
    val_frames: int = 64
    eval_max_depth: float = 80.0
    checkpoint_every: int = 200


# ----------------------------------------------------------------------------
# Data


class EpisodeFrames:
    """Frames of one episode store for training: RGB cached in memory, triplets, cameras.

    ``triplets(split)`` -> (M, 3) int64 global frame indices (t - s, t, t + s) inside one
    episode; "train" / "val" episodes as :func:`~exaug.depthnet.metrics.episode_splits` says.
    """

    def __init__(self, path: str | Path, cfg: TrainConfig):
        from exaug.pipeline.stores import EpisodeStore  # lazy: loads numcodecs, zarr

        self.store = EpisodeStore(path)
        self.path = Path(path)
        n, h, w = self.store.data["rgb"].shape[:3]
        if (self.store.attrs.get("camera") or {}).get("model") == "dual_fisheye":
            raise StageError(f"{path}: frames hold the two lenses of a dual fisheye side by side (GS lens: both); "
                             "depth-train learns from one lens image at a time: ingest its GS with lens: front")
        if (w, h) != (cfg.width, cfg.height):
            raise StageError(f"{path}: frames are {w}x{h}, the depth network is configured for "
                             f"{cfg.width}x{cfg.height}; train stores of one working size together")
        self.rgb = np.asarray(self.store.data["rgb"][:])
        self.pose = np.asarray(self.store.data["pose"][:], dtype=np.float64)
        self.depth_true = self.store.data["depth_true"] if "depth_true" in self.store.data else None
        self.camera = dict(self.store.attrs.get("camera") or {})
        self.mount = self.camera.get("mount")
        self.stride = s = self._stride(cfg)
        splits = episode_splits(self.store)
        self.split_frames = {"train": [], "val": []}
        trip = {"train": [], "val": []}
        for e in range(self.store.n_episodes):
            a, b = self.store.episode_bounds(e)
            key = splits[e]
            self.split_frames[key].append(np.arange(a, b))
            t = np.arange(a + s, b - s)
            if len(t):
                trip[key].append(np.stack([t - s, t, t + s], 1))
        self._trip = {k: (np.concatenate(v) if v else np.zeros((0, 3), np.int64)) for k, v in trip.items()}
        self.fixed: FixedCamera | None = None
        self.fixed_at: dict[int, FixedCamera] = {}  # scale -> camera at that scale's resolution
        if cfg.camera_mode == "calibrated":
            if not self.camera:
                raise StageError(f"{path}: camera_mode calibrated needs the store's camera attribute")
            self.fixed = FixedCamera(self.camera, h, w)
            self.fixed_at[0] = self.fixed
            if cfg.photo_res == "native":
                for s_ in cfg.scales:
                    if s_:
                        sw, sh = w // 2 ** s_, h // 2 ** s_
                        m = Camera.from_manifest(self.camera).resize(sw, sh).to_manifest()
                        self.fixed_at[s_] = FixedCamera(m, sh, sw)

    def _stride(self, cfg: TrainConfig) -> int:
        """Neighbour offset for this store: ``frame_stride``, or the one nearest ``target_baseline``."""
        if cfg.target_baseline <= 0:
            return cfg.frame_stride
        steps = np.concatenate([np.zeros(0)] + [
            np.linalg.norm(np.diff(self.pose[slice(*self.store.episode_bounds(e)), :2], axis=0), axis=1)
            for e in range(self.store.n_episodes)])
        step = float(np.median(steps)) if len(steps) else 0.0
        if step <= 0:
            return cfg.frame_stride
        return max(cfg.frame_stride, int(round(cfg.target_baseline / step)))

    def triplets(self, split: str) -> np.ndarray:
        return self._trip[split]

    def val_frames(self) -> np.ndarray:
        f = self.split_frames["val"]
        return np.concatenate(f) if f else np.zeros(0, np.int64)


def _to_tensor(rgb: np.ndarray, device) -> torch.Tensor:
    return torch.from_numpy(rgb).to(device).permute(0, 3, 1, 2).float().div_(255.0)


def _color_jitter(x: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Same random brightness / contrast / saturation for all frames of a sample: (B, 3, H, W)."""
    b = x.shape[0]
    r = torch.rand(b, 3, generator=gen).to(x.device)
    bright = (0.8 + 0.4 * r[:, 0]).view(b, 1, 1, 1)
    contrast = (0.8 + 0.4 * r[:, 1]).view(b, 1, 1, 1)
    sat = (0.8 + 0.4 * r[:, 2]).view(b, 1, 1, 1)
    x = x * bright
    mean = x.mean((1, 2, 3), keepdim=True)
    x = (x - mean) * contrast + mean
    grey = x.mean(1, keepdim=True)
    x = (x - grey) * sat + grey
    return x.clamp(0, 1)


# ----------------------------------------------------------------------------
# The model


class DepthModel(torch.nn.Module):
    def __init__(self, cfg: TrainConfig):
        super().__init__()
        wm = arch_width(cfg.arch)
        self.encoder = ResnetEncoder(18, width_mult=wm)
        self.decoder = DepthDecoderLearnedCamera(self.encoder.num_ch_enc, cfg.scales, cfg.num_bins, width_mult=wm)
        self.pose = PoseNet(width_mult=wm, t_scale=cfg.pose_t_scale)
        init_camera_head(self.decoder)
        if cfg.init_depth > 0:
            init_disparity(self.decoder, cfg.init_depth, cfg.min_depth, cfg.max_depth)


def init_disparity(dec: DepthDecoderLearnedCamera, depth: float, min_depth: float, max_depth: float) -> None:
    """Start the disparity heads at ``depth`` metres (bias = logit of its sigmoid disparity).

    monodepth2's heads start at sigmoid 0.5, i.e. ~0.2 m with the 0.1-100 m range: long
    trainings recover, a few hundred CPU steps do not.
    """
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    s = min(max((1.0 / depth - min_disp) / (max_disp - min_disp), 1e-4), 1 - 1e-4)
    with torch.no_grad():
        for sc in dec.scales:
            conv = dec.layer(("dispconv", sc)).conv
            conv.bias.fill_(math.log(s / (1 - s)))
            conv.weight.mul_(0.1)


def typical_step(data: list["EpisodeFrames"]) -> np.ndarray:
    """(3,) median camera translation (m, optical frame) from t to t + stride over the training
    triplets of all stores: what the pose net's translation starts at (``pose_t_init``)."""
    ts = []
    for d in data:
        tr = d.triplets("train")
        if len(tr):
            ts.append(odometry_camera_motion(d.pose[tr[:, 1]], d.pose[tr[:, 2]], d.mount)[:, :3, 3])
    return np.median(np.concatenate(ts), axis=0) if ts else np.zeros(3)


def init_camera_head(dec: DepthDecoderLearnedCamera) -> None:
    """Start the learned camera near a moderate field of view (~70 deg across the width).

    Small output weights with biases: slope weights 0.5 (h(r) ~ 1 - r^2), uniform bin
    widths, range 0.5, offset 0.  A zero bias would leave ReLU units dead at the start.
    """
    lin = dec.layer("linear2")
    k = dec.num_bins
    with torch.no_grad():
        lin.weight.mul_(0.01)
        lin.bias.zero_()
        lin.bias[:k] = 0.5
        lin.bias[k:2 * k] = 1.0


def _flip_motion(T: torch.Tensor) -> torch.Tensor:
    Fm = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=T.dtype, device=T.device))
    return Fm @ T @ Fm


class Trainer:
    """Owns the data, the model, the optimiser and the log of one ``depth-train`` run."""

    def __init__(self, cfg: TrainConfig, out: str | Path, device: str = "cpu", resume: bool = False,
                 stream=sys.stderr, require: dict | None = None):
        """``require``: config values the caller asked for explicitly (a preset, options); a
        resumed checkpoint trained with other values is refused instead of silently kept."""
        self.out = Path(out)
        self.device = torch.device(device)
        self.stream = stream
        ck_path = self.out / CHECKPOINT
        state = None
        if ck_path.is_file():
            if not resume:
                raise StageError(f"{ck_path} exists; pass --resume to continue it or choose another --out")
            state = load_checkpoint(ck_path)
            if "optimizer" not in state:
                raise StageError(f"{ck_path}: an exported inference checkpoint (no optimiser state) cannot be "
                                 "resumed; resume from the training run's checkpoint.pt")
            # Checkpoints from before these options were trained with monodepth2's settings.
            old = {"arch": "resnet18", "photo_res": "full", "pose_t_init": False, "pose_t_scale": 0.01,
                   "init_depth": 0.0}
            saved = TrainConfig(**{**old, **state["config"]})
            # A resumed run keeps its model and data; only the length and logging may change.
            differ = {k: (getattr(saved, k), v) for k, v in (require or {}).items()
                      if k not in RESUMABLE and hasattr(saved, k) and getattr(saved, k) != v}
            if differ:
                raise StageError(f"{ck_path} was trained with "
                                 + ", ".join(f"{k}={a!r}" for k, (a, _) in differ.items()) + "; this run asks for "
                                 + ", ".join(f"{k}={b!r}" for k, (_, b) in differ.items())
                                 + ": resume it without those options, or start over in another --out "
                                 "(make depth-train: make clean)")
            for k in RESUMABLE:
                setattr(saved, k, getattr(cfg, k))
            cfg = saved
        elif resume:
            raise StageError(f"{ck_path}: nothing to resume (no checkpoint there)")
        self.cfg = cfg
        if not cfg.episodes:
            raise StageError("depth-train needs at least one --episodes store")
        if cfg.camera_mode not in ("learned", "calibrated"):
            raise StageError(f"camera_mode must be learned or calibrated, got {cfg.camera_mode!r}")
        if cfg.arch not in ARCHS:
            raise StageError(f"arch must be one of {', '.join(ARCHS)}, got {cfg.arch!r}")
        if cfg.photo_res not in ("full", "native"):
            raise StageError(f"photo_res must be full or native, got {cfg.photo_res!r}")
        if cfg.pose_source not in POSE_SOURCES:
            raise StageError(f"pose_source must be one of {', '.join(POSE_SOURCES)}, got {cfg.pose_source!r}")
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.data = [EpisodeFrames(p, cfg) for p in cfg.episodes]
        if cfg.camera_mode == "calibrated":
            for d in self.data:
                for c in d.fixed_at.values():
                    c.to(self.device)
        self.n_train = sum(len(d.triplets("train")) for d in self.data)
        if self.n_train == 0:
            strides = ", ".join(f"{d.path.name}: {d.stride}" for d in self.data)
            raise StageError(f"no training triplets: training episodes need at least 2*stride+1 frames (stride {strides})")
        self.model = DepthModel(cfg)
        residual = cfg.pose_source == "residual"
        self.t_init = typical_step(self.data) if cfg.pose_t_init and not residual else np.zeros(3)
        if (cfg.pose_t_init or residual) and state is None:
            self.model.pose.pose.init_translation(self.t_init)  # residual: the identity correction
        self.model = self.model.to(self.device)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self.step = 0
        if state is not None:
            self.model.encoder.load_state_dict(state["encoder"])
            self.model.decoder.load_state_dict(state["decoder"])
            self.model.pose.load_state_dict(state["pose"])
            self.opt.load_state_dict(state["optimizer"])
            self.step = int(state["step"])
            if "rng" in state:
                self.rng.bit_generator.state = state["rng"]
        self.total_steps = cfg.steps or max(1, math.ceil(self.n_train / cfg.batch)) * cfg.epochs

    # --- one step ------------------------------------------------------------

    def sample(self) -> list[tuple["EpisodeFrames", np.ndarray]]:
        """One batch as (store, (n, 3) triplet rows) groups.

        Each sample picks its store in proportion to the stores' training triplets, so a
        batch mixes datasets: BatchNorm's batch statistics are then the mixture its running
        statistics (used at inference) average over.  One store per batch trains every
        dataset under its own statistics and infers all of them under the mixture's.
        """
        sizes = np.array([len(d.triplets("train")) for d in self.data], dtype=np.float64)
        picks = self.rng.choice(len(self.data), size=self.cfg.batch, p=sizes / sizes.sum())
        groups = []
        for di in range(len(self.data)):
            n = int((picks == di).sum())
            if n:
                trip = self.data[di].triplets("train")
                groups.append((self.data[di], trip[self.rng.integers(0, len(trip), n)]))
        return groups

    def losses(self, groups: list[tuple["EpisodeFrames", np.ndarray]], train: bool = True) -> dict:
        """Total loss and diagnostics of one batch (see :meth:`sample` for ``groups``)."""
        cfg, dev = self.cfg, self.device
        cat = lambda xs: torch.cat(xs, 0) if len(xs) > 1 else xs[0]  # noqa: E731
        imgs = {fid: cat([_to_tensor(d.rgb[rows[:, j]], dev) for d, rows in groups])
                for j, fid in enumerate((-1, 0, 1))}
        T_odo = {fid: cat([torch.from_numpy(odometry_camera_motion(d.pose[rows[:, 1]], d.pose[rows[:, j]],
                                                                   d.mount)).float().to(dev) for d, rows in groups])
                 for j, fid in ((0, -1), (2, 1))}
        # Batch slices of the groups: each calibrated store projects its own samples.
        bounds = np.cumsum([0] + [len(rows) for _, rows in groups])
        spans = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        flip = train and cfg.flip_aug and cfg.camera_mode == "learned" and bool(self.rng.random() < 0.5)
        if flip:
            imgs = {k: torch.flip(v, [3]) for k, v in imgs.items()}
            T_odo = {k: _flip_motion(v) for k, v in T_odo.items()}
        if train and cfg.color_aug:
            # The same jitter for every frame of a sample (same seed per frame): the pose net
            # must not see a brightness change between frames.
            seed = int(self.rng.integers(1 << 31))
            aug = {k: _color_jitter(v, torch.Generator().manual_seed(seed)) for k, v in imgs.items()}
        else:
            aug = imgs
        m = self.model
        outputs, drops, widths, rng_, off = m.decoder(m.encoder(aug[0]))
        H, W = cfg.height, cfg.width
        if cfg.pose_source == "odometry":
            T_pred = T_odo
            ploss = torch.zeros((), device=dev)
        else:
            T_pred = {}
            for fid in (-1, 1):
                pair = torch.cat([aug[fid], aug[0]] if fid < 0 else [aug[0], aug[fid]], 1)
                T_pred[fid], _, _ = m.pose(pair, invert=fid < 0)
                if cfg.pose_source == "residual":
                    T_pred[fid] = T_pred[fid] @ T_odo[fid]
            ploss = sum(pose_loss(T_pred[f], T_odo[f], cfg.pose_rot_weight) for f in (-1, 1)) / 2

        def cameras(s: int, h: int, w: int) -> list[tuple[slice, object]]:
            if cfg.camera_mode == "calibrated":
                return [(sp, d.fixed_at[s] if native else d.fixed) for sp, (d, _) in zip(spans, groups)]
            return [(slice(None), LearnedCamera(drops, widths, rng_, off, h, w))]

        total = torch.zeros((), device=dev)
        out = {}
        photo_total = torch.zeros((), device=dev)
        native = cfg.photo_res == "native"
        ident_full = None
        for s in cfg.scales:
            disp = outputs[("disp", s)]
            if native:
                h, w = disp.shape[-2:]
                imgs_s = {k: (F.interpolate(v, size=(h, w), mode="area") if s else v) for k, v in imgs.items()}
                disp_s = disp
            else:
                h, w, imgs_s = H, W, imgs
                disp_s = F.interpolate(disp, size=(H, W), mode="bilinear", align_corners=False) if s else disp
            _, depth = disp_to_depth(disp_s, cfg.min_depth, cfg.max_depth)
            cams = cameras(s, h, w)  # once per scale: both sources share the target's camera
            warped, valid = [], []
            for fid in (-1, 1):
                T = T_pred[fid]
                wp, vl = [], []
                for sp, cam_s in cams:
                    wp_, vl_ = reproject(imgs_s[fid][sp], depth[sp], T[sp], cam_s)
                    wp.append(wp_)
                    vl.append(vl_)
                warped.append(cat(wp))
                valid.append(cat(vl))
            ident = None
            if cfg.automask:
                # The identity error depends on the images only: once per resolution.
                if native or ident_full is None:
                    ident = identity_error([imgs_s[-1], imgs_s[1]], imgs_s[0])
                    if not native:
                        ident_full = ident
                else:
                    ident = ident_full
            photo, mask = min_reprojection_loss(warped, [imgs_s[-1], imgs_s[1]], imgs_s[0], cfg.automask, valid,
                                                ident=ident)
            color_s = imgs_s[0] if native else (F.interpolate(imgs[0], size=disp.shape[-2:], mode="area")
                                                if s else imgs[0])
            smooth = smoothness_loss(disp, color_s)
            total = total + photo + cfg.smooth_weight * smooth / (2 ** s)
            photo_total = photo_total + photo
            if s == 0:
                out["mask_frac"] = float(mask.mean())
        total = total / len(cfg.scales) + cfg.pose_weight * ploss
        out.update(loss=total, photo=float(photo_total.detach()) / len(cfg.scales), pose=float(ploss.detach()),
                   t_pred=float(T_pred[1][:, :3, 3].detach().norm(dim=1).mean()),
                   t_odo=float(T_odo[1][:, :3, 3].norm(dim=1).mean()))
        return out

    def lr_at(self, step: int) -> float:
        """The learning rate of optimiser step ``step`` (a function of the step: resumes need no state)."""
        cfg = self.cfg
        decayed = cfg.lr_decay_at > 0 and step >= cfg.lr_decay_at * self.total_steps
        return cfg.lr * (0.1 if decayed else 1.0)

    def train_step(self) -> dict:
        self.model.train()
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(self.step)
        out = self.losses(self.sample(), train=True)
        self.opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        self.opt.step()
        self.step += 1
        out["loss"] = float(out["loss"].detach())
        return out

    # --- the loop ------------------------------------------------------------

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        cfg = self.cfg
        t0, frames0, step0 = time.perf_counter(), 0, self.step
        last, val, val_step = {}, {}, None
        while self.step < self.total_steps:
            last = self.train_step()
            frames0 += cfg.batch
            if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                fps = frames0 / max(time.perf_counter() - t0, 1e-9)
                rec = {"step": self.step, "of": self.total_steps, "frames_per_s": round(fps, 2),
                       **{k: round(v, 5) for k, v in last.items()}}
                self._log(rec)
                self._say(f"step {self.step}/{self.total_steps}  loss {last['loss']:.4f}  photo {last['photo']:.4f}"
                          f"  pose {last['pose']:.4f}  |t| {last['t_pred']:.3f}/{last['t_odo']:.3f} m"
                          f"  {fps:.1f} frames/s")
            if cfg.val_every and self.step % cfg.val_every == 0:
                val, val_step = self.validate(), self.step
            if self.step % cfg.checkpoint_every == 0:
                self.save()
        self.save()
        self.export()
        if val_step != self.step:  # not just validated at this very step
            val = self.validate()
        return {"steps": self.step, "trained_steps": self.step - step0, "last": last, "validation": val,
                "frames_per_s": frames0 / max(time.perf_counter() - t0, 1e-9)}

    @torch.no_grad()
    def validate(self) -> dict:
        """Metric and median-scaled errors on held-out frames with truth (if any)."""
        cfg = self.cfg
        self.model.eval()
        results = {}
        for d in self.data:
            frames = d.val_frames()
            if d.depth_true is None or not len(frames):
                continue
            pick = frames[np.linspace(0, len(frames) - 1, min(cfg.val_frames, len(frames))).astype(int)]
            ev = DepthEvaluator(cfg.min_depth, cfg.eval_max_depth)
            for i in range(0, len(pick), 16):
                idx = pick[i:i + 16]
                x = _to_tensor(d.rgb[idx], self.device)
                outputs, *_ = self.model.decoder(self.model.encoder(x), compute_scales=[0])
                _, depth = disp_to_depth(outputs[("disp", 0)], cfg.min_depth, cfg.max_depth)
                gt = np.asarray(d.depth_true.get_orthogonal_selection((idx,)), dtype=np.float32)
                ev.add(gt, depth[:, 0].cpu().numpy())
            results[str(d.path)] = ev.result()
        if results:
            self._log({"step": self.step, "validation": results})
            for k, r in results.items():
                mm, md = r.get("metric", {}), r.get("median", {})
                if mm:
                    self._say(f"val {Path(k).name} ({r['frames']} frames): metric AbsRel {mm['abs_rel']:.3f} "
                              f"RMSE {mm['rmse']:.3f} d1 {mm['a1']:.3f} | median-scaled AbsRel "
                              f"{md['abs_rel']:.3f} d1 {md['a1']:.3f} | scale gt/pred {r['scale_ratio']:.3f}")
        self.model.train()
        return results

    def save(self) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        state = {
            "format": "exaug.depth-checkpoint/1",
            "config": asdict(self.cfg),
            "encoder": self.model.encoder.state_dict(),
            "decoder": self.model.decoder.state_dict(),
            "pose": self.model.pose.state_dict(),
            "optimizer": self.opt.state_dict(),
            "step": self.step,
            "rng": self.rng.bit_generator.state,
        }
        path = self.out / CHECKPOINT
        tmp = path.with_suffix(".tmp")
        save_torch(state, tmp)
        tmp.replace(path)  # a kill mid-save never leaves a half checkpoint
        return path

    def export(self, path: str | Path | None = None) -> Path:
        """Write the inference-only checkpoint (float16 depth encoder + decoder, config)."""
        path = Path(path) if path is not None else self.out / MODEL
        half = lambda sd: {k: (v.half() if v.is_floating_point() else v) for k, v in sd.items()}  # noqa: E731
        # Episode paths relative to the model's folder: a shippable file holds no absolute paths,
        # so the same training gives the same bytes in any checkout.
        config = {**asdict(self.cfg), "episodes": [os.path.relpath(p, path.resolve().parent) for p in self.cfg.episodes]}
        state = {"format": "exaug.depth-checkpoint/1", "config": config, "step": self.step,
                 "encoder": half(self.model.encoder.state_dict()), "decoder": half(self.model.decoder.state_dict()),
                 "inference_only": True}
        tmp = path.with_suffix(".tmp")
        save_torch(state, tmp)
        tmp.replace(path)
        return path

    def _log(self, rec: dict) -> None:
        with open(self.out / LOG, "a") as fh:
            fh.write(json.dumps(rec, default=float) + "\n")

    def _say(self, text: str) -> None:
        if self.stream is not None:
            self.stream.write(text + "\n")
            self.stream.flush()


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise StageError(f"{path}: checkpoint not found (write one with exaug depth-train)")
    state = load_torch(path, what="depth checkpoint")
    if not isinstance(state, dict) or state.get("format") != "exaug.depth-checkpoint/1":
        raise StageError(f"{path}: not an exaug depth-train checkpoint (format exaug.depth-checkpoint/1)")
    return state
