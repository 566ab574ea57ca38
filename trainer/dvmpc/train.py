"""``exaug dvmpc-train``: train DVMPC's predictor, estimator and PoliNet on shard stores.

Config (YAML file, or a dict for :func:`train_dvmpc`; paths relative to the file)::

    out: ../out/demo/train/dvmpc
    shards: [../out/demo/shards/source/gs.zarr]   # raw views of one dataset (the paper: GS)
    steps: {predictor: 300, traversability: 150, policy: 300}   # optimiser steps per phase
    batch_size: 16
    lr: 1.0e-3                       # Adam, every phase
    seed: 0
    n_steps: 8                       # N commands / predicted images
    image_size: 48                   # as the policy trainer's: a height, [w, h] or null
    model: {width: 0.5, levels: 3, hidden: 128}
    weights: {k_t: 0.1, k_r: 1.0}    # J = J_img + k_t J_trav + k_r J_ref (losses.py)
    trav_radius: 0.35                # m: the estimator's "free ahead" cylinder (data.free_ahead)
    trav_ahead: 1.5                  # m: how far ahead it reaches (demo GS: 69 % of frames free)
    holdout: 0.2                     # held-out episodes (fidelity is measured on them)
    workers: 1                       # the weights do not depend on it
    threads: auto                    # intra-op CPU threads: auto = the process's cores; the count is
                                     # part of the learning key, since results depend on it
    device: auto
    checkpoint_every: 100
    log_every: 25
    fidelity_samples: 64             # held-out sequences scored for PSNR / SSIM
    picture_samples: 4               # rows of predictions.png

Phases, in order, each on its own seeded sample stream (seed, seed + 1, seed + 2):
``predictor`` (L1 to the true future views), ``traversability`` (BCE to the clouds' labels),
``policy`` (PoliNet through both, frozen: their weights get no gradient and their BatchNorm
statistics do not move).

Determinism: as the ExAug trainer's (:func:`exaug.trainer.train.deterministic_run`): on the
CPU, the same config gives bit-identical weights for any worker count, resumed or not;
train.json's ``determinism`` records the torch version, threads and the deterministic flag.

Run folder::

    config.json, metrics.jsonl (one line per log step: phase, step, loss terms)
    checkpoints/<phase>.pt      {"key", "step", "model", "optimizer"}: a killed run resumes in
                                the phase it was in, from its last checkpoint, and sees the same
                                batches as an uninterrupted run
    model.pt                    {"kind": "dvmpc", "config", "policy_config", "model", "step",
                                "input_size"}: exaug.trainer.loading.load_policy loads it
    fidelity.json               the predictor's PSNR / SSIM per step on held-out episodes, and
                                the same scores of copying the current view
    predictions.png             per sample: the current view and the true future views, and
                                below them the predicted ones
    train.json                  summary, written last
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import click
import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Sampler, default_collate

from exaug.pipeline.checkpoints import load_torch, save_torch
from exaug.pipeline.cliutil import handle_errors, overwrite_option
from exaug.pipeline.devices import resolve_device
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.image_quality import psnr, ssim
from exaug.pipeline.manifests import Field, read_yaml, validate
from exaug.pipeline.progress import Progress
from exaug.pipeline.runner import JobOutput, claim_output
from exaug.trainer.dataset import ShardDataset, ShardSource, collate
from exaug.trainer.dvmpc.data import SequenceDataset, free_ahead
from exaug.trainer.dvmpc.losses import mpc_objective, predictor_loss, traversability_loss
from exaug.trainer.dvmpc.networks import DVMPCPolicy, PoliNet, Predictor, Traversability
from exaug.trainer.loading import CHECKPOINTS_DIR, MODEL_FILE
from exaug.trainer.train import (
    _image_size,
    _non_negative,
    _positive,
    _threads,
    deterministic_run,
    loader_generator,
    read_run_config,
    read_summary,
    resolve_paths,
    seed_worker,
    settle_run,
    trim_metrics,
)

PHASES = ("predictor", "traversability", "policy")
def _steps_schema(defaults: dict) -> dict:
    return {p: Field("int", default=n, check=_positive) for p, n in defaults.items()}


#: DVMPC's settings, in the manifests' typed-schema form (the ExAug trainer's helpers for the checks).
DVMPC_SETTINGS: dict[str, Field] = {
    "name": Field("str"),
    "out": Field("any"),
    "shards": Field("any"),
    # optimiser steps of each phase
    "steps": Field("mapping", schema=_steps_schema({"predictor": 300, "traversability": 150, "policy": 300})),
    "batch_size": Field("int", default=16, check=_positive),
    "lr": Field("float", default=1e-3, check=_positive),
    "seed": Field("int", default=0, check=_non_negative),
    "n_steps": Field("int", default=8, check=_positive),  # predicted steps (8 in DVMPC)
    "image_size": Field("any", check=lambda s: None if s is None else _image_size(s)),
    "model": Field("mapping", schema={
        "width": Field("float", default=0.5, check=_positive),
        "levels": Field("int", default=3, check=_positive),
        "hidden": Field("int", default=128, check=_positive),
    }),
    # J = J_img + k_t J_trav + k_r J_ref
    "weights": Field("mapping", schema={"k_t": Field("float", default=0.1, check=_non_negative),
                                        "k_r": Field("float", default=1.0, check=_non_negative)}),
    "trav_radius": Field("float", default=0.35, check=_positive),  # m: "free" labels, see data.free_ahead
    "trav_ahead": Field("float", default=1.5, check=_non_negative),  # m
    "holdout": Field("float", default=0.2, check=lambda x: None if 0 <= x < 1 else f"a fraction in [0, 1), got {x}"),
    "max_points": Field("int", default=4096, check=_positive),
    "workers": Field("int", default=1, check=_non_negative),
    "threads": Field("any", default="auto", check=_threads),  # as the ExAug trainer's: results depend on it
    "device": Field("str", default="auto"),
    "checkpoint_every": Field("int", default=100, check=_positive),
    "log_every": Field("int", default=25, check=_positive),
    "fidelity_samples": Field("int", default=64, check=_positive),
    "picture_samples": Field("int", default=4, check=_non_negative),
}
#: Keys that do not change what is learned: a run may resume under other values.
NON_LEARNING_KEYS = ("name", "out", "workers", "device", "checkpoint_every", "log_every", "fidelity_samples",
                     "picture_samples")
#: Keys a run plan sets itself.
PLAN_KEYS = ("name", "out", "shards")
#: Called after every optimiser step with (phase, step); tests set it to interrupt a run.
_after_step = None


def validate_settings(settings: dict, file=None, prefix: str = "") -> dict:
    """A run manifest's ``experiments.dvmpc`` (without the plan's keys), checked: a ManifestError
    names ``file`` and ``prefix + key``.  Returns the settings given (not the defaults)."""
    schema = {k: f for k, f in DVMPC_SETTINGS.items() if k not in PLAN_KEYS}
    validate(settings or {}, schema, file, Path("."), prefix)
    return dict(settings or {})


def resolve_config(config: dict, base: Path | None = None, file=None) -> dict:
    return resolve_paths(validate(config, DVMPC_SETTINGS, file, base or Path.cwd()), base, file)


def learning_key(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in NON_LEARNING_KEYS}


class _Stream(Sampler):
    def __init__(self, start: int, stop: int):
        self.start, self.stop = start, stop

    def __iter__(self):
        return iter(range(self.start, self.stop))

    def __len__(self):
        return self.stop - self.start


def _dataset(cfg: dict, cls, length: int, seed: int, split: str = "train"):
    return cls([ShardSource.coerce(s) for s in cfg["shards"]], n_steps=cfg["n_steps"], length=length, seed=seed,
               split=split, holdout=cfg["holdout"], image_size=cfg["image_size"], max_points=cfg["max_points"])


def build_networks(cfg: dict, w_max: float) -> DVMPCPolicy:
    m, n = cfg["model"], cfg["n_steps"]
    return DVMPCPolicy(Predictor(n_steps=n, width=m["width"], levels=m["levels"]),
                       Traversability(width=m["width"], levels=m["levels"] + 1),
                       PoliNet(n_steps=n, width=m["width"], levels=m["levels"] + 2, hidden=m["hidden"], w_max=w_max))


def training_w_max(ds: ShardDataset) -> float:
    """The training robot's angular limit [rad/s] (the largest of the stores' robots), PoliNet's
    output range; at least the fastest recorded turn, so every teleoperated command is reachable."""
    w = 0.0
    for ix in ds.index:
        robot = ix.attrs.get("robot") or {}
        w = max(w, float(robot.get("w_max") or 0.0), float(np.nanmax(np.abs(ix.vel[:, 1]))) if len(ix.vel) else 0.0)
    return w if w > 0 else 1.0


def _phase_loss(phase: str, model: DVMPCPolicy, b: dict, cfg: dict) -> dict:
    if phase == "predictor":
        pred = model.predictor(b["image_c"], b["vel"], b["dt"])
        loss = predictor_loss(pred, b["future"].float() / 255.0)
        return {"loss": loss}
    if phase == "traversability":
        labels = free_ahead(b, cfg["trav_radius"], cfg["trav_ahead"])
        logits = model.traversability.logits(b["image_c"])
        with torch.no_grad():
            acc = ((logits > 0).float() == labels).float().mean()
        return {"loss": traversability_loss(logits, labels), "accuracy": acc, "free_fraction": labels.mean()}
    vel = model.polinet(b["image_c"], b["image_g"], b["v_max"])
    pred = model.predictor(b["image_c"], vel, b["dt"])
    trav = model.traversability(pred)
    w = cfg["weights"]
    t = mpc_objective(pred, b["image_g"].float() / 255.0, trav, vel, b["vel_target"], b["v_max"],
                      model.polinet.w_max, w["k_t"], w["k_r"])
    t["loss"] = t.pop("total")
    return t


def _params(model: DVMPCPolicy, phase: str):
    return {"predictor": model.predictor, "traversability": model.traversability, "policy": model.polinet}[phase]


def train_only(model: DVMPCPolicy, net: torch.nn.Module) -> None:
    """Make ``net`` (one of ``model``'s three networks) the only one that learns: the others are
    frozen (no gradient, eval-mode BatchNorm whose statistics do not move)."""
    model.eval()
    for p in model.parameters():
        p.requires_grad_(False)
    net.train()
    for p in net.parameters():
        p.requires_grad_(True)


def _train_phase(phase: str, k: int, model: DVMPCPolicy, cfg: dict, out: Path, device, progress: bool):
    net = _params(model, phase)
    steps, B = cfg["steps"][phase], cfg["batch_size"]
    opt = torch.optim.Adam(net.parameters(), lr=cfg["lr"])
    ck_file = out / CHECKPOINTS_DIR / f"{phase}.pt"
    step = 0
    if ck_file.is_file():
        ck = load_torch(ck_file, map_location=device, what="DVMPC checkpoint")
        if ck["key"] != learning_key(cfg):
            raise StageError(f"{out}: holds a DVMPC run of a different config; use another folder or delete it")
        net.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
    if step >= steps:
        return
    # a killed run logged this phase past its checkpoint: those lines are logged again below
    log = out / "metrics.jsonl"
    trim_metrics(log, lambda r: r.get("phase") != phase or int(r.get("step", 0)) <= step)
    train_only(model, net)
    cls = SequenceDataset if phase == "predictor" else ShardDataset
    ds = _dataset(cfg, cls, steps * B, cfg["seed"] + k)
    loader = DataLoader(ds, batch_size=B, sampler=_Stream(step * B, steps * B),
                        collate_fn=default_collate if phase == "predictor" else collate,
                        num_workers=cfg["workers"], prefetch_factor=4 if cfg["workers"] else None,
                        pin_memory=device.type == "cuda", worker_init_fn=seed_worker,
                        generator=loader_generator(cfg["seed"] + k))
    bar = Progress(steps, f"train dvmpc {phase}", initial=step, enabled=progress)
    t0 = time.perf_counter()
    with log.open("a") as metrics:
        for batch in loader:
            b = {kk: v.to(device, non_blocking=True) for kk, v in batch.items()}
            terms = _phase_loss(phase, model, b, cfg)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            step += 1
            bar.update(1, frames=B)
            if not math.isfinite(terms["loss"].item()):
                raise StageError(f"{out}: the DVMPC {phase} loss became {terms['loss'].item()} at step {step}; lower lr")
            if step % cfg["log_every"] == 0 or step == steps:
                rec = {"phase": phase, "step": step, **{kk: float(v.detach()) for kk, v in terms.items()},
                       "time": time.perf_counter() - t0}
                metrics.write(json.dumps(rec) + "\n")
                metrics.flush()
            if step % cfg["checkpoint_every"] == 0 or step == steps:
                tmp = ck_file.with_suffix(".pt.tmp")
                save_torch({"key": learning_key(cfg), "step": step, "model": net.state_dict(),
                            "optimizer": opt.state_dict()}, tmp)
                tmp.replace(ck_file)  # atomic: a kill never leaves half a checkpoint
            if _after_step is not None:
                _after_step(phase, step)
    bar.close()
    net.eval()


def is_run_folder(out: Path) -> bool:
    """True when ``out`` holds a DVMPC run (to resume or to find finished): its ``config.json``,
    written before any checkpoint, is a DVMPC train config."""
    cfg = read_run_config(out)
    return (cfg is not None and {"shards", "steps", "seed", "n_steps", "trav_radius"} <= set(cfg)
            and isinstance(cfg["steps"], dict) and set(cfg["steps"]) == set(PHASES))


def train_dvmpc(config: dict, run_dir: str | Path | None = None, base: Path | None = None,
                progress: bool = True, overwrite: bool = False) -> Path:
    """Train DVMPC's three networks; returns the run folder (see the module docstring).

    The run folder gets the runner's output checks, as the ExAug trainer's: never a shard it reads
    or a folder holding one, never a folder that is not a DVMPC run unless ``overwrite`` (which
    replaces it)."""
    cfg = resolve_config(config, base)
    out = settle_run(cfg, run_dir)
    claim_output(JobOutput("dvmpc-train", out, {f"shards[{i}]": s["path"] for i, s in enumerate(cfg["shards"])},
                           owns=is_run_folder), overwrite)
    out.mkdir(parents=True, exist_ok=True)
    done = read_summary(out / "train.json", "DVMPC train summary")
    if done is not None and done["learning_key"] == learning_key(cfg):
        return out
    (out / CHECKPOINTS_DIR).mkdir(exist_ok=True)
    device = resolve_device(cfg["device"])
    # Fixed threads, deterministic kernels, seeded generators; restored when the run ends.
    with deterministic_run(cfg["seed"], cfg["threads"], device) as determinism:
        return _fit(cfg, out, device, determinism, progress)


def _fit(cfg: dict, out: Path, device: torch.device, determinism: dict, progress: bool) -> Path:
    """:func:`train_dvmpc`'s three phases, inside :func:`deterministic_run` (torch seeded)."""
    summary = out / "train.json"
    probe = _dataset(cfg, ShardDataset, 1, cfg["seed"])
    input_size = list(probe.image_size)
    model = build_networks(cfg, training_w_max(probe)).to(device)
    (out / "config.json").write_text(json.dumps(cfg, indent=2))  # first: the folder is now this run's
    (out / "checkpoints").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    for k, phase in enumerate(PHASES):
        _train_phase(phase, k, model, cfg, out, device, progress)
        # A later phase (or a resumed run) starts from this phase's final weights.
        ck = load_torch(out / CHECKPOINTS_DIR / f"{phase}.pt", map_location=device, what="DVMPC checkpoint")
        _params(model, phase).load_state_dict(ck["model"])
    model.eval()
    seconds = time.perf_counter() - t0
    total = sum(cfg["steps"].values())
    save_torch({"kind": "dvmpc", "config": cfg, "policy_config": model.config, "model": model.state_dict(),
                "step": total, "input_size": input_size}, out / MODEL_FILE)
    fid = fidelity(model, cfg, out, device)
    (out / "fidelity.json").write_text(json.dumps(fid, indent=2))
    summary.write_text(json.dumps({
        "name": cfg["name"], "variant": "dvmpc", "steps": total, "learning_key": learning_key(cfg),
        "seconds": seconds, "steps_per_s": total / max(seconds, 1e-9), "device": str(device),
        "determinism": determinism,
        "fidelity": {k: fid.get(k) for k in ("psnr", "ssim", "psnr_copy", "ssim_copy", "samples")}}, indent=2))
    return out


def _u8(x: torch.Tensor) -> np.ndarray:
    """(3, H, W) float [0, 1] or uint8 -> (H, W, 3) uint8."""
    if x.is_floating_point():
        x = (x.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8)
    return x.permute(1, 2, 0).cpu().numpy()


def fidelity(model: DVMPCPolicy, cfg: dict, out: Path, device) -> dict:
    """The predictor's PSNR / SSIM against the true future views of held-out episodes, per step
    and overall, next to copying the current view; writes predictions.png.  Commands are the
    recorded ones (the predictor is judged, not PoliNet)."""
    try:
        ds = _dataset(cfg, SequenceDataset, cfg["fidelity_samples"], cfg["seed"] + 100, split="test")
    except StoreError as e:
        return {"samples": 0, "note": f"no held-out sequences: {e}"}
    loader = DataLoader(ds, batch_size=16, shuffle=False, collate_fn=default_collate, num_workers=0)
    n = cfg["n_steps"]
    scores: dict[str, list[list[float]]] = {k: [[] for _ in range(n)] for k in ("psnr", "ssim", "psnr_copy", "ssim_copy")}
    rows: list = []
    with torch.inference_mode():
        for batch in loader:
            pred = model.predictor(batch["image_c"].to(device), batch["vel"].to(device), batch["dt"].to(device)).cpu()
            for b in range(pred.shape[0]):
                cur = _u8(batch["image_c"][b])
                mask = np.ones(cur.shape[:2], bool)
                true_row, pred_row = [cur], [np.full_like(cur, 255)]
                for i in range(n):
                    t, p = _u8(batch["future"][b, i]), _u8(pred[b, i])
                    scores["psnr"][i].append(psnr(p, t, mask))
                    scores["ssim"][i].append(ssim(p, t, mask))
                    scores["psnr_copy"][i].append(psnr(cur, t, mask))
                    scores["ssim_copy"][i].append(ssim(cur, t, mask))
                    true_row.append(t)
                    pred_row.append(p)
                if len(rows) < 2 * cfg["picture_samples"]:
                    rows += [np.concatenate(true_row, axis=1), np.concatenate(pred_row, axis=1)]

    def finite_mean(v):
        v = [x for x in v if math.isfinite(x)]
        return float(np.mean(v)) if v else None

    res = {"samples": len(ds), "split": "test", "n_steps": n, "image_size": list(ds.image_size),
           "step_s": float(np.mean([ix.dt for ix in ds.index]))}
    for k, per in scores.items():
        res[k + "_per_step"] = [finite_mean(v) for v in per]
        res[k] = finite_mean([x for v in per for x in v])
    if rows:
        sheet = np.concatenate(rows, axis=0)
        if sheet.shape[0] < 240:  # small demo images: enlarge so the sheet is readable
            f = int(math.ceil(240 / sheet.shape[0]))
            sheet = cv2.resize(sheet, (sheet.shape[1] * f, sheet.shape[0] * f), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(out / "predictions.png"), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        res["picture"] = "predictions.png: per sample, the current view then the true views after steps 1..N; " \
                         "below, the predicted views"
    return res


def load_config(path: str | Path) -> dict:
    path = Path(path).resolve()
    return resolve_config(read_yaml(path), path.parent, path)


@click.command("dvmpc-train")
@click.argument("config", type=click.Path(dir_okay=False))
@click.option("--out", "out", type=click.Path(file_okay=False), default=None, help="Run folder (overrides 'out').")
@click.option("--workers", type=int, default=None, help="DataLoader workers (overrides 'workers').")
@click.option("--device", default=None, help="auto | cpu | cuda (overrides 'device').")
@overwrite_option
@handle_errors
def dvmpc_train_cmd(config, out, workers, device, overwrite):
    """Train the DVMPC baseline (predictor, traversability estimator, PoliNet) on shard stores."""
    cfg = load_config(config)
    for k, v in (("workers", workers), ("device", device)):
        if v is not None:
            cfg[k] = v
    run = train_dvmpc(cfg, run_dir=out, overwrite=overwrite)
    s = json.loads((run / "train.json").read_text())
    f = s["fidelity"]
    click.echo(f"{run}: {s['steps']} steps, {s['steps_per_s']:.2f} steps/s; predictor PSNR "
               f"{f.get('psnr') or float('nan'):.2f} dB (copying the current view: "
               f"{f.get('psnr_copy') or float('nan'):.2f} dB)", file=sys.stdout)
