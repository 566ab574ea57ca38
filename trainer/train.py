"""``exaug train``: fit the policy to shard stores with the ExAug objective (or a baseline loss).

Train config (YAML file, or a dict for :func:`train`); paths relative to the file::

    out: ../out/demo/train/full     # run folder (for train(config), or pass run_dir=)
    variant: full                   # full | no-geo | no-aug | imitation
    shards:                         # stores mixed with weights (sampling probabilities)
      - {path: ../out/demo/shards/realsense/gs.zarr, weight: 1.0}
      - {path: ../out/demo/shards/realsense/kitti.zarr, weight: 0.5, pair_window: 2}
    steps: 2000                     # optimiser steps
    batch_size: 32
    lr: 1.0e-3                      # Adam
    seed: 0
    n_steps: 8                      # N_s velocity commands per prediction
    image_size: [128, 128]          # (w, h) px; or h alone (px): w keeps the first store's aspect
                                    # (a 256x128 spherical view is not squashed); null = its size
    model: {width: 1.0, hidden: 256, cond: scales}   # cond: how v_max, dt reach FCv (policy.py)
    weights: {w_g: 5.0e+3, w_d: 0.025, w_t: 0.25}
    radius_range: [0.0, 1.0]        # r_s ~ U, m
    w_limit_range: [0.5, 1.5]       # w_l ~ U, rad/s
    holdout: 0.2                    # held-out episodes, see dataset.split_ranges
    max_points: 4096
    workers: 2                      # DataLoader workers (the weights do not depend on it)
    threads: auto                   # intra-op CPU threads of the training process: auto = every
                                    # core this process may run on (its affinity); the count is
                                    # part of the learning key and train.json, since torch's
                                    # results depend on it
    device: auto                    # auto | cpu | cuda
    checkpoint_every: 500
    log_every: 25

Variants: ``full`` is J with the paper's weights; ``no-geo`` sets w_g = 0 (J_geo is still
logged); ``no-aug`` is the full objective on shards rendered with each dataset's *source*
camera (the config's shards say which; the trainer only records the label); ``imitation``
is the baseline trained by l2 on the recorded velocities (no traversability head).

Run folder::

    config.json        the resolved config (absolute shard paths)
    metrics.jsonl      one JSON line per log step: step, loss terms, steps/s, samples/s
    checkpoints/latest.pt, checkpoints/step_XXXXXXX.pt
                       {"config", "policy_config", "model", "optimizer", "step"}
    model.pt           the final policy: {"config", "policy_config", "model", "step"}
    train.json         summary, written last: the run is finished when it exists; its
                       ``determinism`` says what the run's reproducibility covers
    mask.png           the training coverage mask at the policy's input size (255 = pixels
                       the training renders covered, dataset.coverage_mask); also in model.pt
                       as ``input_mask`` (h, w) bool.  Inference multiplies its inputs by it.
    model.pt's ``conditioning``: the (v_max, dt, reach) of each training store and the r_s,
                       ω_l ranges (dataset.conditioning_range); the closed loop feeds these.

Resume: a run folder with ``checkpoints/latest.pt`` of the same config continues from it;
the sample stream is a function of the sample index, so a resumed run sees the same batches
as an uninterrupted one.  A finished run with the same config returns at once.

Determinism (:func:`deterministic_run`): on the CPU, the same config, torch version and CPU
type give bit-identical weights and losses, whatever the loader's worker count and whether
the run was killed and resumed (tests/test_determinism.py).  Training runs with
``torch.use_deterministic_algorithms(True)``, ``threads`` intra-op threads (torch's CPU kernels
split their sums by thread: 2 threads instead of 1 move the tiny test config's weights by
3e-7, so a run is bit-identical for the same thread count; ``auto`` resolves to this process's
core count before the learning key is formed), and torch, numpy and ``random`` seeded from ``seed``.  On CUDA some of the policy's
backward kernels (AdaptiveAvgPool2d, cumsum; DVMPC's bilinear interpolate and grid_sample) have
no deterministic implementation (torch's documentation): there the mode only warns, and
train.json says so.
"""

from __future__ import annotations

import json
import math
import os
import random
import stat
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler

from exaug.pipeline.checkpoints import load_torch, save_torch
from exaug.pipeline.devices import resolve_device
from exaug.pipeline.errors import StageError
from exaug.pipeline.manifests import Field, ManifestError, validate
from exaug.pipeline.progress import Progress
from exaug.pipeline.runner import JobOutput, claim_output
from exaug.trainer import distributed
from exaug.trainer.dataset import ShardDataset, ShardSource, collate, conditioning_range, coverage_mask
from exaug.trainer.loading import CHECKPOINTS_DIR, LATEST_FILE, MODEL_FILE
from exaug.trainer.objective import DEFAULT_WEIGHTS, j_imitation, objective
from exaug.trainer.policy import Policy, policy_inputs
from exaug.trainer.variants import VARIANTS


def _positive(x):
    return None if x > 0 else f"a positive number, got {x!r}"


def _non_negative(x):
    return None if x >= 0 else f"a number >= 0, got {x!r}"


def _range(r):
    return None if 0 <= r[0] <= r[1] else f"[lo, hi] with 0 <= lo <= hi, got {r!r}"


def _threads(x):
    if x == "auto" or (isinstance(x, int) and not isinstance(x, bool) and x > 0):
        return None
    return f"'auto' or a positive integer, got {x!r}"


def default_threads() -> int:
    """Every core this process may run on: its CPU affinity (Linux; a container's or taskset's
    limit), else os.cpu_count()."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _image_size(s):
    """None (the shard's own size), a height (width from the aspect), or [w, h]; at least 8 px."""
    if isinstance(s, int) and not isinstance(s, bool):
        return None if s >= 8 else f"a height of at least 8 px, got {s}"
    if isinstance(s, list) and len(s) == 2 and all(isinstance(x, int) and not isinstance(x, bool) and x >= 8
                                                   for x in s):
        return None
    return f"a height or [w, h] of at least 8 px, got {s!r}"


#: The trainer's settings, in the manifests' typed-schema form (one validator for every config of
#: the project).  ``out`` and ``shards`` are the plan's or the config file's, resolved below.
TRAIN_SETTINGS: dict[str, Field] = {
    "name": Field("str"),
    "out": Field("any"),
    "variant": Field("choice", default="full", choices=VARIANTS),
    "shards": Field("any"),
    "steps": Field("int", default=2000, check=_positive),
    "batch_size": Field("int", default=32, check=_positive),
    "lr": Field("float", default=1e-3, check=_positive),
    "seed": Field("int", default=0, check=_non_negative),
    "n_steps": Field("int", default=8, check=_positive),  # N_s waypoints
    "image_size": Field("any", check=_image_size),
    "model": Field("mapping", schema={
        "width": Field("float", default=1.0, check=_positive),  # channel multiplier of the CNN
        "hidden": Field("int", default=256, check=_positive),  # FC width
        "cond": Field("choice", default="scales", choices=("scales", "raw")),
    }),
    "weights": Field("mapping", schema={k: Field("float", default=v, check=_non_negative)
                                        for k, v in DEFAULT_WEIGHTS.items()}),
    "radius_range": Field("list[float]", default=[0.0, 1.0], length=2, check=_range),  # r_s, m
    "w_limit_range": Field("list[float]", default=[0.5, 1.5], length=2, check=_range),  # w_l, rad/s
    "holdout": Field("float", default=0.2, check=lambda x: None if 0 <= x < 1 else f"a fraction in [0, 1), got {x}"),
    "max_points": Field("int", default=4096, check=_positive),
    # beyond the paper: the probability that I_c is its frame's off-path view (shards rendered with
    # off-path views), and r_s' = r_s + U(lo, hi) for the traversability head (null: r_s' = r_s)
    "offpath": Field("float", default=0.0, check=lambda x: None if 0 <= x <= 1 else f"a probability, got {x}"),
    "radius_trav_extra": Field("list[float]", length=2, check=_range),
    # beyond the paper: K probe arcs per sample that the traversability head learns to score
    # (trainer/dataset.py), so that t_gt = 0 occurs; 0 = the paper's t_gt at the own waypoints only
    "trav_probes": Field("int", default=0, check=_non_negative),
    # beyond the paper: multiply I_c and I_g by the training coverage mask in training too, as the
    # navigator and the evaluation do at inference (the head cannot then learn from pixels that
    # inference blanks: off-path renders colour some outside the mask)
    "mask_inputs": Field("bool", default=False),
    "workers": Field("int", default=2, check=_non_negative),
    # Intra-op CPU threads: "auto" = default_threads(), resolved before the learning key is formed,
    # so a run records (and is deterministic for) the count it used.  2 threads train 1.9x faster
    # than 1 on the 2-core machine (issue 22: 2.1 vs 1.1 steps/s at batch 32, 128x128).
    "threads": Field("any", default="auto", check=_threads),
    "device": Field("str", default="auto"),
    "checkpoint_every": Field("int", default=500, check=_positive),
    "log_every": Field("int", default=25, check=_positive),
}
#: Keys that do not change what is learned: a run may resume under different values.
NON_LEARNING_KEYS = ("name", "out", "workers", "device", "checkpoint_every", "log_every", "steps")
#: Settings a run plan sets itself (paths, the compared variant, the run's name): a run manifest's
#: ``params.train`` holds the others.
PLAN_KEYS = ("name", "out", "shards", "variant")


def validate_settings(settings: dict, file=None, prefix: str = "") -> dict:
    """The trainer's own check of a run manifest's ``params.train`` (settings without the plan's
    keys): an unknown or bad setting is a ManifestError naming ``file`` and ``prefix + key``."""
    schema = {k: f for k, f in TRAIN_SETTINGS.items() if k not in PLAN_KEYS}
    cfg = validate(settings, schema, file, Path("."), prefix)
    return {k: cfg[k] for k in settings}


def resolve_config(config: dict, base: Path | None = None, file=None) -> dict:
    """Validate a train config and fill defaults; shard paths become absolute (relative to ``base``)."""
    cfg = validate(config, TRAIN_SETTINGS, file, base or Path.cwd())
    if cfg["variant"] == "imitation" and cfg["offpath"] > 0:
        # an off-path view has no expert command: the recorded one belongs to the recorded pose
        raise ManifestError(file, "offpath", "imitation learns the recorded commands: train it with offpath 0")
    return resolve_paths(cfg, base, file)


def resolve_paths(cfg: dict, base: Path | None = None, file=None) -> dict:
    """A validated config's ``shards`` as [{path, weight, pair_window}] with absolute paths, and its
    ``out`` absolute (both relative to ``base``); shared by every trainer of the project."""
    if not cfg["shards"] or not isinstance(cfg["shards"], list):
        raise ManifestError(file, "shards", "expected a non-empty list of shard stores (paths or {path, weight})")
    shards = []
    for i, s in enumerate(cfg["shards"]):
        try:
            src = ShardSource.coerce(s, base)
        except StageError as e:
            raise ManifestError(file, f"shards[{i}]", str(e)) from None
        shards.append({"path": str(src.path), "weight": src.weight, "pair_window": src.pair_window})
    cfg["shards"] = shards
    if cfg["out"] is not None:
        p = Path(cfg["out"])
        cfg["out"] = str(((base or Path.cwd()) / p).resolve() if not p.is_absolute() else p)
    return cfg


class _StreamSampler(Sampler):
    """Sample indices [start, stop) of the seeded training stream, resumable at any batch.

    Under DDP (``world`` ranks) every global batch of ``batch`` consecutive indices is cut into
    ``world`` equal slices and rank ``rank`` takes its own: together the ranks see exactly the
    samples of one process at the same global batch, in the same steps."""

    def __init__(self, start: int, stop: int, rank: int = 0, world: int = 1, batch: int | None = None):
        self.start, self.stop = start, stop
        self.rank, self.world = rank, world
        self.batch = batch or max(1, stop - start)

    def __iter__(self):
        if self.world == 1:
            return iter(range(self.start, self.stop))
        b = self.batch // self.world
        return (i for s in range(self.start, self.stop, self.batch)
                for i in range(min(self.stop, s + self.rank * b), min(self.stop, s + (self.rank + 1) * b)))

    def __len__(self):
        if self.world == 1:
            return self.stop - self.start
        return sum(1 for _ in iter(self))


def learning_key(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in NON_LEARNING_KEYS}


def trim_metrics(path: Path, keep) -> None:
    """Rewrite ``path`` (metrics.jsonl) with only the records ``keep(record)`` accepts: a resumed run
    logs again every step after its checkpoint, so the lines a killed run wrote past it go (else
    the file would hold those steps twice).  An unreadable line (a kill mid-write) goes too."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and keep(rec):
            kept.append(line)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(k + "\n" for k in kept))
    tmp.replace(path)


@contextmanager
def deterministic_run(seed: int, threads: int, device: torch.device):
    """Training's global torch state, set for the ``with`` block and restored after it (the
    evaluate stage and the tests call trainers in their own process).

    Inside: ``torch.use_deterministic_algorithms(True)`` (CUDA: warn-only, as the policies use
    backward kernels with no deterministic CUDA implementation; cuBLAS gets the workspace setting
    it needs), ``threads`` intra-op threads, torch / numpy / ``random`` seeded with ``seed``.
    The random number generators' states are restored too.  Yields the record for train.json's
    ``determinism``: torch version, threads, the deterministic flag, warn-only, device type.

    Not covered: another torch version or CPU type (kernels are picked by instruction set), and
    CUDA beyond warn-only (not tested here: no GPU)."""
    cuda = device.type == "cuda"
    warn_only = device.type != "cpu"
    if cuda:
        # cuBLAS is deterministic only with a fixed workspace; read when its handle is created
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    before = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
              torch.get_num_threads(), torch.backends.cudnn.benchmark, random.getstate(), np.random.get_state())
    devices = [device.index if device.index is not None else torch.cuda.current_device()] if cuda else []
    with torch.random.fork_rng(devices=devices):
        try:
            torch.use_deterministic_algorithms(True, warn_only=warn_only)
            torch.backends.cudnn.benchmark = False  # benchmarking picks kernels by timing
            torch.set_num_threads(int(threads))
            random.seed(seed)
            np.random.seed(seed)
            torch.manual_seed(seed)
            yield {"torch": torch.__version__, "threads": int(threads), "deterministic_algorithms": True,
                   "warn_only": warn_only, "device_type": device.type,
                   "covers": "bit-identical weights and losses for the same config, torch version and CPU "
                             "type, any loader worker count, killed and resumed or not"
                             + ("" if device.type == "cpu" else " (not guaranteed on CUDA: warn-only)")}
        finally:
            torch.use_deterministic_algorithms(before[0], warn_only=before[1])
            torch.set_num_threads(before[2])
            torch.backends.cudnn.benchmark = before[3]
            random.setstate(before[4])
            np.random.set_state(before[5])


def seed_worker(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: a worker's numpy / ``random`` from the seed torch gave it
    (the loader's seeded generator + worker id).  The samples themselves are a pure function of
    (seed, index) and need none of it: this keeps any other randomness in a worker reproducible
    too.  (No ``cv2.setNumThreads`` here: in a forked worker of a process whose OpenCV thread
    pool already ran, it waits forever on a lock the fork copied held.)"""
    s = torch.initial_seed() % 2 ** 32
    np.random.seed(s)
    random.seed(s)


def loader_generator(seed: int) -> torch.Generator:
    """The DataLoader's own generator (worker seeds), so building a loader draws nothing from
    torch's global generator."""
    return torch.Generator().manual_seed(int(seed))


def make_dataset(cfg: dict, length: int, split: str = "train", **over) -> ShardDataset:
    kw = dict(n_steps=cfg["n_steps"], length=length, seed=cfg["seed"], split=split, holdout=cfg["holdout"],
              image_size=cfg["image_size"], radius_range=cfg["radius_range"], w_limit_range=cfg["w_limit_range"],
              max_points=cfg["max_points"], offpath=cfg["offpath"],
              radius_trav_extra=cfg["radius_trav_extra"], trav_probes=cfg["trav_probes"])
    kw.update(over)
    return ShardDataset([ShardSource.coerce(s) for s in cfg["shards"]], **kw)


def loss_terms(model: Policy, batch: dict, cfg: dict, device, input_mask: torch.Tensor | None = None) -> dict:
    """The variant's loss on a batch (on ``device``): a dict with ``loss`` and the logged terms.
    ``input_mask`` (h, w) bool: multiplies both images first (``mask_inputs``)."""
    b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if input_mask is not None:
        m = input_mask.to(device=device, dtype=b["image_c"].dtype)
        b["image_c"], b["image_g"] = b["image_c"] * m, b["image_g"] * m
    out = model(**policy_inputs(b))
    w = cfg["weights"]
    if cfg["variant"] == "imitation":
        with torch.no_grad():
            terms = objective(out, b, w_g=w["w_g"], w_d=w["w_d"], w_t=w["w_t"])
        terms["imitation"] = j_imitation(out["vel"], b["vel_target"])
        terms["loss"] = terms["imitation"]
        return terms
    w_g = 0.0 if cfg["variant"] == "no-geo" else w["w_g"]
    terms = objective(out, b, w_g=w_g, w_d=w["w_d"], w_t=w["w_t"])
    terms["loss"] = terms["total"]
    return terms


def build_policy(cfg: dict) -> Policy:
    return Policy(n_steps=cfg["n_steps"], width=float(cfg["model"]["width"]), hidden=int(cfg["model"]["hidden"]),
                  predict_trav=cfg["variant"] != "imitation", cond=str(cfg["model"].get("cond", "scales")))


def settle_run(cfg: dict, run_dir: str | Path | None) -> Path:
    """A resolved config's run folder (``run_dir`` overrides ``out``) and the settings that depend
    on where and how it runs: ``threads: auto`` becomes the count, ``name`` defaults to the folder's.
    Shared by every trainer of the project (this one, DVMPC's)."""
    if cfg["threads"] == "auto":
        cfg["threads"] = default_threads()
    if run_dir is not None:
        cfg["out"] = str(Path(run_dir).resolve())
    if not cfg["out"]:
        raise ManifestError(None, "out", "expected the run folder (config 'out' or run_dir=)")
    out = Path(cfg["out"])
    cfg["name"] = cfg["name"] or out.name
    return out


def read_run_config(out: Path) -> dict | None:
    """A run folder's ``config.json`` (written before anything else of a run) as a mapping, or None
    where it is missing, not a regular file or not a JSON mapping.  Shared by every trainer's
    :func:`is_run_folder`."""
    f = Path(out) / "config.json"
    if f.is_symlink() or not f.is_file():  # never a link's target, never a read that blocks (a FIFO)
        return None
    try:
        cfg = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    return cfg if isinstance(cfg, dict) else None


def is_run_folder(out: Path) -> bool:
    """True when ``out`` holds a run of this trainer (to resume or to find finished): its
    ``config.json`` is a train config."""
    cfg = read_run_config(out)
    return cfg is not None and {"variant", "shards", "steps", "seed"} <= set(cfg)


def read_summary(path: Path, what: str = "train summary") -> dict | None:
    """The finished run's ``train.json`` at ``path``, or None where nothing is there.

    A folder of a run of this trainer may still hold a file of another tool or a damaged one at
    that name: anything that is not a regular file holding a JSON mapping with a ``learning_key``
    is a :class:`StageError` naming the file and what it holds (the run neither resumes over it
    nor replaces it, and never writes through a link or into a FIFO planted there)."""
    path = Path(path)
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    except OSError as e:
        raise StageError(f"{path}: cannot read the {what} ({e.strerror})") from None
    fix = "move it away or choose another --out"
    if not stat.S_ISREG(st.st_mode):
        kind = ("a symbolic link" if stat.S_ISLNK(st.st_mode) else "a folder" if stat.S_ISDIR(st.st_mode)
                else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "a device or socket")
        raise StageError(f"{path}: expected this trainer's {what} (a JSON file), got {kind}; {fix}")
    if st.st_size > 64 << 20:
        raise StageError(f"{path}: expected this trainer's {what}, got a file of {st.st_size} bytes; {fix}")
    try:
        done = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError):
        raise StageError(f"{path}: not a {what} (not JSON); {fix}") from None
    except OSError as e:
        raise StageError(f"{path}: cannot read the {what} ({e.strerror})") from None
    if not isinstance(done, dict) or not isinstance(done.get("learning_key"), dict):
        got = "a JSON mapping without learning_key" if isinstance(done, dict) else f"JSON {type(done).__name__}"
        raise StageError(f"{path}: not a {what} of this trainer (got {got}; expected a JSON mapping with "
                         f"learning_key); {fix}")
    return done


def train(config: dict, run_dir: str | Path | None = None, base: Path | None = None, progress: bool = True,
          overwrite: bool = False) -> Path:
    """Train a policy; returns the run folder (see the module docstring for its contents).

    ``config``: a train config dict (validated with defaults; relative shard paths are taken
    relative to ``base``, default the current folder).  ``run_dir`` overrides ``config['out']``.
    The run folder gets the runner's output checks (:func:`~exaug.pipeline.runner.claim_output`):
    never a shard it reads or a folder holding one, never a folder that is not a run of this
    trainer unless ``overwrite`` (which replaces it).
    """
    cfg = resolve_config(config, base)
    out = settle_run(cfg, run_dir)
    claim_output(JobOutput("train", out, {f"shards[{i}]": s["path"] for i, s in enumerate(cfg["shards"])},
                           owns=is_run_folder), overwrite)
    out.mkdir(parents=True, exist_ok=True)
    done = read_summary(out / "train.json")
    if done is not None:
        if (done.get("learning_key") == learning_key(cfg)
                and done.get("steps") == cfg["steps"]):
            return out

    # Under torchrun: one process group, this rank's device, its slice of every global batch.
    dd, dev_name = distributed.setup(str(cfg["device"]))
    B = cfg["batch_size"]
    if B % dd.world:
        raise StageError(f"{out}: batch_size {B} does not split over {dd.world} processes; use a multiple")
    device = resolve_device(dev_name)
    # A fixed thread count (``threads``), not the machine's: results depend on it.  Loader workers
    # take cores too; an oversubscribed OpenMP pool spins and runs several times slower than one
    # thread (measured: 1.9 s vs 0.1 s a step on 2 cores), hence the default of one.
    with deterministic_run(cfg["seed"], cfg["threads"], device) as determinism:
        return _fit(cfg, out, dd, device, determinism, progress)


def _fit(cfg: dict, out: Path, dd, device: torch.device, determinism: dict, progress: bool) -> Path:
    """:func:`train`'s optimisation, inside :func:`deterministic_run` (torch seeded)."""
    B = cfg["batch_size"]
    ck_dir = out / CHECKPOINTS_DIR
    summary = out / "train.json"
    model = build_policy(cfg).to(device)
    if dd.world > 1:
        distributed.convert_batchnorm(model)  # the global batch's statistics, as in one process
    opt = torch.optim.Adam(model.parameters(), lr=cfg["lr"])
    step = 0
    latest = ck_dir / LATEST_FILE
    if latest.is_file():
        ck = load_torch(latest, map_location=device, what="policy checkpoint")
        if learning_key(ck["config"]) != learning_key(cfg):
            raise StageError(f"{out}: holds a run of a different config; use another folder or delete it "
                             "to start over")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
    net = model
    if dd.world > 1:
        from torch.nn.parallel import DistributedDataParallel  # only under torchrun with several processes

        net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if dd.main:
        (out / "config.json").write_text(json.dumps(cfg, indent=2))
    ds = make_dataset(cfg, length=cfg["steps"] * B)
    input_size = list(ds.image_size)  # (w, h) the policy sees: evaluation resizes to it
    extras = training_inputs(ds, cfg)
    if dd.main and extras["input_mask"] is not None:
        write_mask_png(out / MASK_FILE, extras["input_mask"].numpy())
    sampler = _StreamSampler(step * B, cfg["steps"] * B, dd.rank, dd.world, B)
    loader = DataLoader(ds, batch_size=B // dd.world, sampler=sampler, collate_fn=collate,
                        num_workers=cfg["workers"], persistent_workers=False, drop_last=False,
                        prefetch_factor=4 if cfg["workers"] else None, pin_memory=device.type == "cuda",
                        worker_init_fn=seed_worker, generator=loader_generator(cfg["seed"]))
    if dd.main:
        trim_metrics(out / "metrics.jsonl", lambda r: int(r.get("step", 0)) <= step)
    metrics = (out / "metrics.jsonl").open("a") if dd.main else None  # metrics and checkpoints: rank 0

    bar = Progress(cfg["steps"], f"train {cfg['name']} ({cfg['variant']})", initial=step,
                   enabled=progress and dd.main)
    t0 = time.perf_counter()
    t_log, n_log = t0, 0
    start_step = step
    model.train()
    last = {}
    # converted once to the images' dtype and device: loss_terms' .to is then a no-op each step
    input_mask = extras["input_mask"].to(device=device, dtype=torch.uint8) \
        if cfg["mask_inputs"] and extras["input_mask"] is not None else None
    for batch in loader:
        terms = loss_terms(net, batch, cfg, device, input_mask)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()
        step += 1
        n_log += 1
        bar.update(1, frames=B)
        loss = distributed.mean_over_ranks(terms["loss"], dd).item()  # every rank stops together
        if not math.isfinite(loss):
            raise StageError(f"{out}: the loss became {loss} at step {step}; lower lr")
        if step % cfg["log_every"] == 0 or step == cfg["steps"]:
            now = time.perf_counter()
            sps = n_log / max(now - t_log, 1e-9)
            last = {k: float(distributed.mean_over_ranks(v, dd).item()) for k, v in terms.items()
                    if torch.is_tensor(v) and v.ndim == 0}
            rec = {"step": step, **last, "steps_per_s": sps, "samples_per_s": sps * B, "time": now - t0}
            if dd.main:
                metrics.write(json.dumps(rec) + "\n")
                metrics.flush()
            t_log, n_log = now, 0
        if dd.main and (step % cfg["checkpoint_every"] == 0 or step == cfg["steps"]):
            _save_checkpoint(ck_dir, model, opt, cfg, step, input_size, extras)
    bar.close()
    if not dd.main:
        distributed.teardown(dd)
        return out
    metrics.close()
    seconds = time.perf_counter() - t0
    save_torch({"config": cfg, "policy_config": model.config, "model": model.state_dict(), "step": step,
                "input_size": input_size, **extras}, out / MODEL_FILE)
    summary.write_text(json.dumps({
        "name": cfg["name"], "variant": cfg["variant"], "steps": step, "learning_key": learning_key(cfg),
        "seconds": seconds, "steps_per_s": (step - start_step) / max(seconds, 1e-9), "final": last,
        "device": str(device), "processes": dd.world, "determinism": determinism,
        "conditioning": extras["conditioning"],
        "input_mask_coverage": None if extras["input_mask"] is None else float(extras["input_mask"].float().mean())},
        indent=2))
    distributed.teardown(dd)
    return out


MASK_FILE = "mask.png"


def training_inputs(ds: ShardDataset, cfg: dict) -> dict:
    """What inference needs to know of the training inputs, saved with every checkpoint:
    ``input_mask`` ((h, w) bool tensor at the input size, or None: a tensor, since checkpoints
    load with weights_only) and ``conditioning`` (dataset.conditioning_range)."""
    m = coverage_mask(ds)
    return {"input_mask": None if m is None else torch.from_numpy(m),
            "conditioning": conditioning_range(ds, cfg["radius_range"], cfg["w_limit_range"])}


def write_mask_png(path: Path, mask: np.ndarray) -> None:
    """``mask`` (h, w) bool as an 8-bit grey PNG (255 inside)."""
    import cv2  # lazy: loads cv2 (only the mask picture needs it)

    if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8)):
        raise StageError(f"{path}: could not write the coverage mask PNG")


def _save_checkpoint(ck_dir: Path, model, opt, cfg, step, input_size=None, extras=None) -> None:
    ck_dir.mkdir(exist_ok=True)
    state = {"config": cfg, "policy_config": model.config, "model": model.state_dict(),
             "optimizer": opt.state_dict(), "step": step, "input_size": input_size, **(extras or {})}
    tmp = ck_dir / (LATEST_FILE + ".tmp")
    save_torch(state, tmp)
    save_torch(state, ck_dir / f"step_{step:07d}.pt")
    tmp.replace(ck_dir / LATEST_FILE)  # atomic: a kill never leaves a half-written latest.pt
