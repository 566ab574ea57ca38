"""Policies the navigator can call: a trained run folder (``exaug train``'s model.pt).

The interface (duck-typed, what :class:`exaug.navigation.navigator.Navigator` calls)::

    prepare(image (H, W, 3) uint8 RGB) -> whatever predict takes (here: the image resized
        to the policy's input size, cv2 INTER_AREA as the trainer's dataset does, then
        multiplied by the run's training coverage mask: the pixels its training renders
        covered; the rest were always black in training)
    predict(image_c, goals: list of prepared images, cond: Conditioning)
        -> {"vel": (K, N_s, 2) [v m/s, ω rad/s], "waypoints": (K, N_s, 3) [x, y, yaw] robot
            frame, "trav": (K, N_s) in (0, 1) or None}     numpy, one row per goal

:class:`TrainedPolicy` runs the trained π_θ(I_c, I_g, r_s, ω_l, v_max, dt) of
:mod:`exaug.trainer.policy` on a batch of goals at once (the localisation window is one
forward pass).  A DVMPC run folder (:mod:`exaug.trainer.dvmpc`) runs the same way; its
``trav`` is its estimator's P(free) on the images it predicts after each command.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exaug.trainer.loading import load_policy, resize_to_input


class TrainedPolicy:
    """``run_dir``: a trained run folder (model.pt, else checkpoints/latest.pt).  ``mask``:
    apply its training coverage mask (run folders older than the mask have none: no masking).

    ``trained``: the run's training conditioning (trainer.dataset.conditioning_range) or None;
    ``cond_mode``: how its network takes v_max and dt ("scales" or "raw")."""

    def __init__(self, run_dir: str | Path, device: str = "cpu", mask: bool = True):
        import torch  # lazy: loads torch

        self.torch = torch
        self.run_dir = Path(run_dir)
        self.model, self.cfg = load_policy(self.run_dir, device=device)
        self.device = device
        size = self.cfg.get("image_size")
        self.input_size = (int(size[0]), int(size[1])) if size else None
        # DVMPC has no traversability head but a safety signal of its own (its estimator on the
        # images it predicts): the navigator's safety check uses whichever the policy has.
        self.has_trav = self.model.fct is not None or getattr(self.model, "kind", None) == "dvmpc"
        self.n_steps = self.model.n_steps
        self.variant = self.cfg.get("variant")
        m = self.cfg.get("input_mask")
        if m is not None and self.input_size is not None and m.shape != (self.input_size[1], self.input_size[0]):
            raise ValueError(f"{self.run_dir}: its input mask is {m.shape[1]}x{m.shape[0]} px, expected the "
                             f"policy's input size {self.input_size[0]}x{self.input_size[1]}")
        self.mask = m if mask else None  # (h, w) bool
        self.trained = self.cfg.get("trained_conditioning")
        self.cond_mode = str((getattr(self.model, "config", None) or {}).get("cond", "scales"))

    def prepare(self, image: np.ndarray) -> np.ndarray:
        img = resize_to_input(np.asarray(image, np.uint8), self.input_size)
        if self.mask is not None:
            img = img * self.mask[..., None].astype(np.uint8)
        return np.ascontiguousarray(img)

    def predict(self, image_c: np.ndarray, goals: list, cond) -> dict:
        torch = self.torch
        K = len(goals)
        ic = torch.from_numpy(image_c).permute(2, 0, 1)[None].expand(K, -1, -1, -1)
        ig = torch.from_numpy(np.stack(goals)).permute(0, 3, 1, 2)

        def full(x):
            return torch.full((K,), float(x), dtype=torch.float32)

        with torch.inference_mode():
            out = self.model(ic.to(self.device), ig.to(self.device), full(cond.radius), full(cond.w_limit),
                             full(cond.v_max), full(cond.dt), radius_trav=full(cond.radius_trav))
        trav = out["trav"] if out["trav"] is not None else out.get("safety_trav")
        return {"vel": out["vel"].cpu().numpy().astype(np.float64),
                "waypoints": out["waypoints"].cpu().numpy().astype(np.float64),
                "trav": None if trav is None else trav.cpu().numpy().astype(np.float64)}

    def describe(self) -> dict:
        return {"run": str(self.run_dir), "variant": self.variant, "input_size": self.input_size,
                "n_steps": self.n_steps, "traversability": self.has_trav,
                "input_mask": None if self.mask is None else round(float(self.mask.mean()), 4)}
