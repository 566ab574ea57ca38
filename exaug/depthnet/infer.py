"""Batched depth inference: a trained checkpoint or the official weights -> z-depth in metres.

``DepthPredictor.predict(rgb)`` takes (B, H, W, 3) uint8 frames at the store's
working size and returns (B, H, W) float32 z-depth plus the per-frame learned
camera (flip-averaged as the released ExAug code does: the disparity of the
flipped image is flipped back and averaged; camera outputs are averaged as they are).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .decoder import DepthDecoderLearnedCamera, disp_to_depth
from .resnet import ResnetEncoder


def ellipse_mask(height: int, width: int) -> torch.Tensor:
    """(H, W) 1 inside the ellipse inscribed in the image, 0 outside (the official fisheye mask)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                          indexing="ij")
    inside = ((u - width / 2) ** 2) / (width / 2) ** 2 + ((v - height / 2) ** 2) / (height / 2) ** 2 < 1.0
    return inside.float()


class DepthPredictor:
    """Encoder + decoder in inference mode on ``device``.

    ``size`` = (width, height) of the network input; frames of another size are
    resized to it (area) and depth is resized back (nearest).  ``min_depth`` /
    ``max_depth`` are the disparity range (m); ``scale`` multiplies the depth (1 for
    networks trained with the odometry pose loss).
    """

    def __init__(self, encoder: ResnetEncoder, decoder: DepthDecoderLearnedCamera, size=(416, 128),
                 min_depth: float = 0.1, max_depth: float = 100.0, flip: bool = True, mask: bool = False,
                 device: str | torch.device = "cpu", scale: float = 1.0, threads: int | None = None,
                 optimize: bool = False):
        self.device = torch.device(device)
        self.encoder = encoder.eval().to(self.device)
        self.decoder = decoder.eval().to(self.device)
        self.width, self.height = int(size[0]), int(size[1])
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.flip, self.scale = bool(flip), float(scale)
        self.mask = ellipse_mask(self.height, self.width).to(self.device) if mask else None
        if threads:
            torch.set_num_threads(int(threads))
        self._frozen = None
        # optimize: a frozen TorchScript graph (BatchNorm folded into the convolutions,
        # oneDNN layouts), built lazily on the first batch; bench() measures both paths.
        self.optimize = bool(optimize)

    @classmethod
    def from_checkpoint(cls, path: str | Path, device="cpu", **kw) -> "DepthPredictor":
        from .train import load_checkpoint

        ck = load_checkpoint(path)
        cfg = ck["config"]
        enc, dec = ResnetEncoder(18), DepthDecoderLearnedCamera(ResnetEncoder().num_ch_enc, cfg["scales"],
                                                               cfg["num_bins"])
        enc.load_state_dict(ck["encoder"])
        dec.load_state_dict(ck["decoder"])
        p = cls(enc, dec, (cfg["width"], cfg["height"]), cfg["min_depth"], cfg["max_depth"], device=device, **kw)
        p.checkpoint = ck
        return p

    @classmethod
    def from_official(cls, weights_dir: str | Path, device="cpu", **kw) -> "DepthPredictor":
        from .official import load_official

        enc, dec, meta = load_official(weights_dir)
        p = cls(enc, dec, (meta["width"], meta["height"]), 0.1, 100.0, device=device, **kw)
        p.meta = meta
        return p

    def _forward(self, x: torch.Tensor):
        if self.optimize:
            if self._frozen is None:
                self._frozen = _freeze(_Net(self.encoder, self.decoder), x)
            with torch.no_grad():
                return self._frozen(x)
        return _Net(self.encoder, self.decoder)(x)

    @torch.no_grad()
    def predict(self, rgb: np.ndarray) -> tuple[np.ndarray, dict]:
        """(B, H, W, 3) uint8 -> depth (B, H, W) float32 m and camera {drops, widths, range, offset}
        as (B, K) / (B, 2) float32 arrays."""
        rgb = np.asarray(rgb)
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"expected frames of shape (B, H, W, 3), got {rgb.shape}")
        b, h, w, _ = rgb.shape
        x = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device).permute(0, 3, 1, 2).float() / 255.0
        if (h, w) != (self.height, self.width):
            x = F.interpolate(x, size=(self.height, self.width), mode="area")
        if self.mask is not None:
            x = x * self.mask
        if self.flip:
            x = torch.cat([x, torch.flip(x, [3])], 0)
        disp, drops, widths, rng, off = self._forward(x)
        if self.flip:
            disp = 0.5 * (disp[:b] + torch.flip(disp[b:], [3]))
            drops, widths = 0.5 * (drops[:b] + drops[b:]), 0.5 * (widths[:b] + widths[b:])
            rng, off = 0.5 * (rng[:b] + rng[b:]), 0.5 * (off[:b] + off[b:])
        _, depth = disp_to_depth(disp, self.min_depth, self.max_depth)
        depth = depth * self.scale
        if (h, w) != (self.height, self.width):
            depth = F.interpolate(depth, size=(h, w), mode="nearest")
        cam = {"drops": drops.float().cpu().numpy(), "widths": widths.float().cpu().numpy(),
               "range": rng.float().cpu().numpy(), "offset": off.float().cpu().numpy()}
        return depth[:, 0].float().cpu().numpy(), cam


class _Net(torch.nn.Module):
    """Encoder + decoder as one module returning tensors only (scale-0 disparity + camera)."""

    def __init__(self, encoder, decoder):
        super().__init__()
        self.encoder, self.decoder = encoder, decoder

    def forward(self, x):
        outputs, drops, widths, rng, off = self.decoder(self.encoder(x), compute_scales=[0])
        return outputs[("disp", 0)], drops, widths, rng, off


def _freeze(net: torch.nn.Module, example: torch.Tensor):
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the fixed input size
        traced = torch.jit.trace(net.eval(), example, strict=False, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))
