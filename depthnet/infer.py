"""Batched depth inference: a trained checkpoint or the official weights -> z-depth in metres.

``DepthPredictor.predict(rgb)`` takes (B, H, W, 3) uint8 frames at the store's
working size and returns (B, H, W) float32 z-depth plus the per-frame learned
camera (flip-averaged as the released ExAug code does: the disparity of the
flipped image is flipped back and averaged; camera outputs are averaged as they are).

Speed (CPU): the network runs as a fused copy - BatchNorm folded into the preceding
convolutions, weights and activations in channels_last (NHWC, what oneDNN's
convolutions want), under ``torch.inference_mode``.  The copy computes the same
function (float32 rounding differences only, ~1e-6 in disparity); the loaded modules
and their state dicts are untouched.  ``optimize`` picks the path:

* ``"eager"``: the modules as loaded (reference);
* ``"fused"`` (default): the fused copy;
* ``"jit"``: the fused copy (with the modules' decoder) traced and frozen with TorchScript;
* ``"compile"``: the fused copy through ``torch.compile`` (Inductor, needs a C++
  compiler); the first batch compiles (tens of seconds); on any failure it falls
  back to ``"fused"`` and records why in ``compile_error``.

Measured (official layout, batch 16, one thread, AMD EPYC AVX2): fused 9.2 frames/s, compile 7.0
(after 108 s of compiling), jit 7.0: the default stays "fused".
"""

from __future__ import annotations

import copy
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.utils.fusion import fuse_conv_bn_eval

from exaug.depthnet.decoder import DepthDecoderLearnedCamera, disp_to_depth
from exaug.depthnet.official import load_official
from exaug.depthnet.resnet import ResNet18, ResnetEncoder, arch_width
from exaug.depthnet.train import load_checkpoint

OPTIMIZE = ("eager", "fused", "jit", "compile")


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
                 optimize: str = "fused"):
        self.device = torch.device(device)
        self.encoder = encoder.eval().to(self.device)
        self.decoder = decoder.eval().to(self.device)
        self.width, self.height = int(size[0]), int(size[1])
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.flip, self.scale = bool(flip), float(scale)
        self.mask = ellipse_mask(self.height, self.width).to(self.device) if mask else None
        if threads:
            torch.set_num_threads(int(threads))
        if optimize not in OPTIMIZE:
            raise ValueError(f"optimize must be one of {', '.join(OPTIMIZE)}, got {optimize!r}")
        self.optimize = optimize
        self.compile_error: str | None = None
        self.compile_s: float | None = None  # seconds the first (compiling) batch took
        self._net = None  # built lazily on the first batch

    @classmethod
    def from_checkpoint(cls, path: str | Path, device="cpu", **kw) -> "DepthPredictor":
        ck = load_checkpoint(path)
        cfg = ck["config"]
        wm = arch_width(cfg.get("arch", "resnet18"))
        enc = ResnetEncoder(18, width_mult=wm)
        dec = DepthDecoderLearnedCamera(enc.num_ch_enc, cfg["scales"], cfg["num_bins"], width_mult=wm)
        # Exported (fp16) checkpoints load into float32 modules: load_state_dict casts.
        enc.load_state_dict(ck["encoder"])
        dec.load_state_dict(ck["decoder"])
        p = cls(enc, dec, (cfg["width"], cfg["height"]), cfg["min_depth"], cfg["max_depth"], device=device, **kw)
        p.checkpoint = ck
        return p

    @classmethod
    def from_official(cls, weights_dir: str | Path, device="cpu", **kw) -> "DepthPredictor":
        enc, dec, meta = load_official(weights_dir)
        p = cls(enc, dec, (meta["width"], meta["height"]), 0.1, 100.0, device=device, **kw)
        p.meta = meta
        return p

    def _build(self, x: torch.Tensor):
        net = _Net(self.encoder, self.decoder).eval()
        if self.optimize == "eager":
            return net
        if self.optimize == "jit":  # the modules' decoder: a trace does not follow writes into views
            return _freeze(fuse_for_inference(net, merge_decoder=False), x.contiguous(memory_format=torch.channels_last))
        fused = fuse_for_inference(net)
        if self.optimize == "compile":
            try:
                comp = torch.compile(fused, dynamic=False)
                t0 = time.perf_counter()
                comp(x.contiguous(memory_format=torch.channels_last))  # compiles now, not mid-store
                self.compile_s = time.perf_counter() - t0
                return comp
            except Exception as e:  # noqa: BLE001 - no compiler, unsupported op, ...: run uncompiled
                self.compile_error = f"{type(e).__name__}: {e}"[:500]
        return fused

    def _forward(self, x: torch.Tensor):
        if self.optimize != "eager":
            x = x.contiguous(memory_format=torch.channels_last)
        if self._net is None:
            self._net = self._build(x)
        return self._net(x)

    @torch.inference_mode()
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
        return depth[:, 0].float().cpu().contiguous().numpy(), cam


class _Net(torch.nn.Module):
    """Encoder + decoder as one module returning tensors only (scale-0 disparity + camera)."""

    def __init__(self, encoder, decoder):
        super().__init__()
        self.encoder, self.decoder = encoder, decoder

    def forward(self, x):
        outputs, drops, widths, rng, off = self.decoder(self.encoder(x), compute_scales=[0])
        return outputs[("disp", 0)], drops, widths, rng, off


def _fold(conv: torch.nn.Conv2d, bn: torch.nn.BatchNorm2d) -> torch.nn.Conv2d:
    return fuse_conv_bn_eval(conv.eval(), bn.eval())


def _reflect_border(p: torch.Tensor) -> torch.Tensor:
    """Fill the one-pixel border of ``p`` (B, C, H + 2, W + 2) as ``ReflectionPad2d(1)`` does from its
    interior: rows first, then whole columns (so the corners reflect both ways)."""
    p[:, :, 0, 1:-1].copy_(p[:, :, 2, 1:-1])
    p[:, :, -1, 1:-1].copy_(p[:, :, -3, 1:-1])
    p[:, :, :, 0].copy_(p[:, :, :, 2])
    p[:, :, :, -1].copy_(p[:, :, :, -3])
    return p


def _padded(b: int, c: int, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    return torch.empty((b, c, h + 2, w + 2), dtype=like.dtype, device=like.device,
                       memory_format=torch.channels_last)


def reflect_pad(x: torch.Tensor) -> torch.Tensor:
    """``ReflectionPad2d(1)(x)`` (the same values), channels_last."""
    b, c, h, w = x.shape
    p = _padded(b, c, h, w, x)
    p[:, :, 1:-1, 1:-1].copy_(x)
    return _reflect_border(p)


def elu_reflect_pad(x: torch.Tensor) -> torch.Tensor:
    """``ReflectionPad2d(1)(ELU(x))``: the ELU of a convolution's output written once, straight into the
    padded tensor the next convolution reads (the modules write it, ELU it in place, then pad a copy)."""
    b, c, h, w = x.shape
    p = _padded(b, c, h, w, x)
    torch._C._nn.elu(x, 1.0, 1.0, 1.0, out=p[:, :, 1:-1, 1:-1])
    return _reflect_border(p)


def upsample_cat_reflect_pad(x: torch.Tensor, skip: torch.Tensor | None) -> torch.Tensor:
    """``ReflectionPad2d(1)(cat([nearest 2x upsample of x, skip], 1))``, written in one pass into the
    padded tensor (the modules write the upsampled copy, the concatenation, then the padded copy)."""
    b, c, h, w = x.shape
    cs = 0 if skip is None else skip.shape[1]
    p = _padded(b, c + cs, 2 * h, 2 * w, x)
    # Each source pixel to the two columns of the even rows, then the even rows to the odd ones: three
    # plain strided copies run 4x faster than one copy from a 6-d broadcast view (same values).
    up = p[:, :c, 1:-1, 1:-1]
    even = up[:, :, 0::2]
    even[:, :, :, 0::2].copy_(x)
    even[:, :, :, 1::2].copy_(x)
    up[:, :, 1::2].copy_(even)
    if skip is not None:
        p[:, c:, 1:-1, 1:-1].copy_(skip)
    return _reflect_border(p)


class _InferenceDecoder(torch.nn.Module):
    """:class:`DepthDecoderLearnedCamera`'s forward pass with the same layers and the same values, its
    data movement merged: each ELU is written straight into the reflection-padded tensor that the
    next 3x3 convolution reads (:func:`elu_reflect_pad`), and each level's upsampling, skip
    concatenation and padding are one pass (:func:`upsample_cat_reflect_pad`).  On the CPU the
    decoder's pad, cat, upsample and ELU passes were a quarter of the official layout's time."""

    def __init__(self, dec: DepthDecoderLearnedCamera):
        super().__init__()
        self.dec = dec

    def forward(self, features, compute_scales=None):
        dec = self.dec
        scales = dec.scales if compute_scales is None else list(compute_scales)
        outputs = {}
        x = reflect_pad(features[-1])
        for i in range(4, -1, -1):
            h = dec.layer(("upconv", i, 0)).conv.conv(x)
            h = F.elu(h, inplace=True)  # at half the next level's resolution: a quarter of its pixels
            skip = features[i - 1] if dec.use_skips and i > 0 else None
            h = dec.layer(("upconv", i, 1)).conv.conv(upsample_cat_reflect_pad(h, skip))
            x = elu_reflect_pad(h)
            if i in scales:
                outputs[("disp", i)] = dec.sigmoid(dec.layer(("dispconv", i)).conv(x))
        drops, widths, cam_range, cam_offset = dec.camera_head(features[-1])
        return outputs, drops, widths, cam_range, cam_offset


def fuse_for_inference(net: torch.nn.Module, merge_decoder: bool = True) -> torch.nn.Module:
    """An inference copy of ``net`` (a :class:`_Net` or anything holding ResnetEncoders):
    every conv + BatchNorm pair of the ResNet encoders folded into one conv (y = W'x + b'
    with W' = W g / sqrt(var + eps), b' = beta - g mean / sqrt(var + eps)), channels_last;
    with ``merge_decoder``, a learned-camera decoder runs as :class:`_InferenceDecoder` (the same
    layers, its padding merged into the passes before it) where its 3x3 convolutions reflection-pad.

    Uses the running statistics, so it equals ``net.eval()``; the original is not modified.
    """
    net = copy.deepcopy(net).eval()
    if merge_decoder and isinstance(getattr(net, "decoder", None), DepthDecoderLearnedCamera) and all(
            isinstance(m.pad, torch.nn.ReflectionPad2d) for m in net.decoder.modules() if hasattr(m, "pad")):
        net.decoder = _InferenceDecoder(net.decoder)
    ident = torch.nn.Identity
    for m in net.modules():
        if isinstance(m, ResNet18):
            m.conv1, m.bn1 = _fold(m.conv1, m.bn1), ident()
            for layer in (m.layer1, m.layer2, m.layer3, m.layer4):
                for blk in layer:
                    blk.conv1, blk.bn1 = _fold(blk.conv1, blk.bn1), ident()
                    blk.conv2, blk.bn2 = _fold(blk.conv2, blk.bn2), ident()
                    if blk.downsample is not None:
                        blk.downsample = torch.nn.Sequential(_fold(blk.downsample[0], blk.downsample[1]))
    for p in net.parameters():
        p.requires_grad_(False)
    return net.to(memory_format=torch.channels_last)


def _freeze(net: torch.nn.Module, example: torch.Tensor):
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the fixed input size
        traced = torch.jit.trace(net.eval(), example, strict=False, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))
