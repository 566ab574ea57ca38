"""Loading a trained policy from its run folder: the one interface evaluation, the conditioning
sweep and the closed-loop navigator load policies through.

It knows the run folder's checkpoint files and the two checkpoint kinds (the ExAug policy of
:mod:`exaug.trainer.policy`; DVMPC's, ``kind: dvmpc``, of :mod:`exaug.trainer.dvmpc.networks`)
and nothing of training: importing it imports no trainer, optimiser or stage.
"""

from __future__ import annotations

import numbers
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
    """The trained policy of a run folder (``model.pt``, else the latest checkpoint) and its config.

    Any file that is not a checkpoint this exaug wrote (a list, DVMPC without its networks, a config
    of the wrong type, tensors of other shapes, a bad input_size or input_mask, NaN weights) is one
    StageError naming the file; the network is built on torch's meta device and checked against the
    file's shapes before anything is allocated."""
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
    model: Policy | DVMPCPolicy
    try:
        if ck.get("kind") == "dvmpc":  # the DVMPC baseline: the same calling convention (trainer/dvmpc)
            _check_shapes(f, DVMPCPolicy.from_config, ck)
            model, cfg = load_dvmpc(ck, device)
        else:
            _check_shapes(f, Policy.from_config, ck)
            model = Policy.from_config(ck["policy_config"]).to(device)
            model.load_state_dict(state)
            cfg = dict(ck["config"])
            cfg["variant"]  # noqa: B018 - a train config names its variant
        size = ck.get("input_size")
        if size:
            if not (isinstance(size, (list, tuple)) and len(size) == 2
                    and all(isinstance(v, numbers.Integral) and 0 < int(v) <= 16384 for v in size)):
                raise ValueError(f"input_size {size!r} is not [width, height] in pixels")
            cfg["image_size"] = list(size)  # the resolved (w, h), also for a height-only setting
        mask = ck.get("input_mask")
        if mask is not None and not (torch.is_tensor(mask) and mask.dim() == 2):
            raise ValueError(f"input_mask is {type(mask).__name__}, expected a 2-D tensor")
    except StageError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise StageError(f"{f}: not a policy checkpoint this exaug can load ({type(e).__name__}: {first})") from None
    model.eval()
    if ck.get("kind") == "dvmpc":
        return model, cfg
    # a run folder older than the coverage mask and the conditioning record loads without them
    cfg["input_mask"] = None if mask is None else np.asarray(mask.cpu().numpy(), bool)
    cfg["trained_conditioning"] = ck.get("conditioning")
    return model, cfg


def _check_shapes(f: Path, build, ck: dict) -> None:
    """Build the network of ``ck["policy_config"]`` on torch's meta device (no memory) and refuse,
    naming the first tensor, a checkpoint whose tensors are not that network's: a hostile or
    damaged config (``hidden: 10**12``) would otherwise allocate without bound before
    ``load_state_dict`` saw the mismatch.  The network then built is the size of the file's tensors."""
    state = ck.get("model")
    if not isinstance(state, dict):
        raise StageError(f"{f}: not a policy checkpoint this exaug can load (its 'model' is "
                         f"{type(state).__name__}, expected a mapping of tensors)")
    with torch.device("meta"):
        want = {k: tuple(v.shape) for k, v in build(ck["policy_config"]).state_dict().items()}
    have = {k: tuple(v.shape) for k, v in state.items() if torch.is_tensor(v)}
    for k in sorted(set(want) | set(have)):
        if want.get(k) != have.get(k):
            raise StageError(f"{f}: not a policy checkpoint this exaug can load (tensor {k}: the file holds "
                             f"{have.get(k, 'none')}, its policy_config builds {want.get(k, 'none')})")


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
