"""Loading a trained policy from its run folder: the one interface evaluation, the conditioning
sweep and the closed-loop navigator load policies through.

It knows the run folder's checkpoint files and the two checkpoint kinds (the ExAug policy of
:mod:`exaug.trainer.policy`; DVMPC's, ``kind: dvmpc``, of :mod:`exaug.trainer.dvmpc.networks`)
and nothing of training: importing it imports no trainer, optimiser or stage.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from exaug.pipeline.checkpoints import load_torch
from exaug.pipeline.errors import StageError
from exaug.trainer.dvmpc.networks import DVMPCPolicy
from exaug.trainer.policy import Policy

#: In a run folder: the finished run's policy, and the checkpoint a run in progress (or killed)
#: last saved (``CHECKPOINTS_DIR/LATEST_FILE``).
MODEL_FILE = "model.pt"
CHECKPOINTS_DIR = "checkpoints"
LATEST_FILE = "latest.pt"


def resize_to_input(image: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """An image (H, W, ...) at the policy's input ``size`` (w, h) (None: as it is): cv2 INTER_AREA,
    the one resize of every policy input, training samples and the navigator's frames alike."""
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        image = cv2.resize(image, tuple(size), interpolation=cv2.INTER_AREA)
    return image


def load_policy(run_dir: str | Path, device="cpu") -> tuple[Policy | DVMPCPolicy, dict]:
    """The trained policy of a run folder (``model.pt``, else the latest checkpoint) and its config."""
    run_dir = Path(run_dir)
    f = run_dir / MODEL_FILE
    if not f.is_file():
        f = run_dir / CHECKPOINTS_DIR / LATEST_FILE
    if not f.is_file():
        raise StageError(f"{run_dir}: no trained policy (model.pt or checkpoints/latest.pt); run exaug train")
    ck = load_torch(f, map_location=device, what="policy checkpoint")
    if not isinstance(ck, dict):
        raise StageError(f"{f}: not a policy checkpoint (expected a mapping with model and policy_config, "
                         f"got {type(ck).__name__})")
    state: Any = ck.get("model")  # the checkpoint's, whatever it holds: checked below
    if isinstance(state, dict):
        # a diverged run's weights load and run, and the robot silently stands still: refuse them
        bad = [k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point()
               and not bool(torch.isfinite(v).all())]
        if bad:
            raise StageError(f"{f}: {len(bad)} weight tensor(s) hold NaN or Inf (first: {bad[0]}); "
                             "the training diverged: retrain (a lower lr)")
    if ck.get("kind") == "dvmpc":  # the DVMPC baseline: the same calling convention (trainer/dvmpc)
        return load_dvmpc(ck, device)
    try:
        model = Policy.from_config(ck["policy_config"]).to(device)
        model.load_state_dict(state)
        cfg = dict(ck["config"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StageError(f"{f}: not a policy checkpoint this exaug can load ({type(e).__name__}: {first})") from None
    model.eval()
    if ck.get("input_size"):
        cfg["image_size"] = list(ck["input_size"])  # the resolved (w, h), also for a height-only setting
    # a run folder older than the coverage mask and the conditioning record loads without them
    cfg["input_mask"] = None if ck.get("input_mask") is None else np.asarray(ck["input_mask"].cpu().numpy(), bool)
    cfg["trained_conditioning"] = ck.get("conditioning")
    return model, cfg


def load_dvmpc(ck: dict, device="cpu") -> tuple[DVMPCPolicy, dict]:
    """The DVMPC policy of a loaded model.pt (``kind: dvmpc``) and its config, in
    :func:`load_policy`'s form (``image_size`` the resolved (w, h))."""
    model = DVMPCPolicy.from_config(ck["policy_config"]).to(device)
    model.load_state_dict(ck["model"])
    model.eval()
    cfg = dict(ck["config"], variant="dvmpc")
    if ck.get("input_size"):
        cfg["image_size"] = list(ck["input_size"])
    return model, cfg
