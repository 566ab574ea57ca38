"""Loading the ExAug authors' released depth weights (``encoder.pth``, ``depth.pth``).

The release (NHirose/Monocular-depth-esatimation-in-ExAug, "our trained model")
is two PyTorch state dicts, loaded there into monodepth2's ``ResnetEncoder(18)``
and ``DepthDecoder_learned_camera(num_ch_enc, [0, 1, 2, 3], 16)``.  The layout we
load, key by key:

``encoder.pth``
    ``encoder.conv1.weight`` (64, 3, 7, 7); ``encoder.bn1.{weight,bias,running_mean,
    running_var,num_batches_tracked}``; ``encoder.layer{1..4}.{0,1}.{conv1,bn1,conv2,bn2}.*``;
    ``encoder.layer{2,3,4}.0.downsample.{0,1}.*`` (1x1 conv + BN); ``encoder.fc.{weight,bias}``
    (1000, 512) / (1000,) - plus three non-tensor entries monodepth2 adds when saving:
    ``height`` (128), ``width`` (416), ``use_stereo`` (False).
``depth.pth``
    ``decoder.{0..9}.conv.conv.{weight,bias}`` (upconv ConvBlocks, i = 4..0, j = 0, 1),
    ``decoder.{10..13}.conv.{weight,bias}`` (dispconv, scales 0..3),
    ``decoder.{20,21,22}.{weight,bias}`` (512 -> 512 3x3 stride-2 convs),
    ``decoder.23.{weight,bias}`` (256, 1024), ``decoder.24.{weight,bias}`` (2B+4, 256), B = 16.

Loading is strict: every key must be present with its shape and no other key may
appear (BatchNorm ``num_batches_tracked`` counters, which old PyTorch versions did
not save, are the one tolerated absence).  A mismatch raises :class:`WeightsError`
listing the missing, unexpected and mis-shaped keys.
"""

from __future__ import annotations

from pathlib import Path

import torch

from exaug.depthnet.decoder import DepthDecoderLearnedCamera
from exaug.depthnet.resnet import ResnetEncoder
from exaug.pipeline.checkpoints import load_torch
from exaug.pipeline.errors import StageError

ENCODER_FILE = "encoder.pth"
DEPTH_FILE = "depth.pth"
#: Non-tensor entries of a monodepth2 ``encoder.pth``.
ENCODER_META_KEYS = ("height", "width", "use_stereo")
OFFICIAL_BINS = 16
OFFICIAL_SCALES = (0, 1, 2, 3)


class WeightsError(StageError):
    """A weights file is missing, unreadable or does not match the expected layout."""


def _read(path: Path) -> dict:
    if not path.is_file():
        raise WeightsError(f"{path}: weights file not found (expected the authors' {path.name}; "
                           "download the ExAug depth model and pass its folder with --weights-dir)")
    obj = load_torch(path, what="state dict", error=WeightsError)
    if not isinstance(obj, dict):
        raise WeightsError(f"{path}: expected a state dict (mapping of names to tensors), got {type(obj).__name__}")
    return obj


def check_state_dict(module: torch.nn.Module, state: dict, path: Path, limit: int = 12) -> None:
    """Raise :class:`WeightsError` unless ``state`` has exactly ``module``'s keys and shapes."""
    want = module.state_dict()
    missing = [k for k in want if k not in state and not k.endswith("num_batches_tracked")]
    unexpected = [k for k in state if k not in want]
    shapes = [f"{k}: file {tuple(state[k].shape)}, expected {tuple(want[k].shape)}"
              for k in want if k in state and (not torch.is_tensor(state[k]) or state[k].shape != want[k].shape)]
    if not (missing or unexpected or shapes):
        return

    def listing(title, items):
        if not items:
            return ""
        more = f" ... and {len(items) - limit} more" if len(items) > limit else ""
        return f"\n  {title} ({len(items)}): " + ", ".join(items[:limit]) + more

    raise WeightsError(
        f"{path}: the keys do not match the expected {type(module).__name__} layout"
        + listing("missing", missing) + listing("unexpected", unexpected) + listing("wrong shape", shapes))


def load_encoder(path: str | Path) -> tuple[ResnetEncoder, dict]:
    """``encoder.pth`` -> (ResnetEncoder in eval mode, {"height", "width", "use_stereo"})."""
    path = Path(path)
    state = _read(path)
    meta = {k: state.pop(k) for k in ENCODER_META_KEYS if k in state}
    absent = [k for k in ENCODER_META_KEYS if k not in meta]
    if absent:
        raise WeightsError(f"{path}: missing the entries {', '.join(absent)} that a monodepth2 encoder.pth "
                           "holds beside the weights (is this a depth.pth or another network?)")
    enc = ResnetEncoder(18, num_input_images=1)
    check_state_dict(enc, state, path)
    enc.load_state_dict(state, strict=False)  # only num_batches_tracked may be absent (checked above)
    meta = {"height": int(meta["height"]), "width": int(meta["width"]), "use_stereo": bool(meta["use_stereo"])}
    return enc.eval(), meta


def load_decoder(path: str | Path, num_ch_enc=None) -> DepthDecoderLearnedCamera:
    """``depth.pth`` -> DepthDecoderLearnedCamera (scales 0..3; bins read from the last layer)."""
    path = Path(path)
    state = _read(path)
    bins = OFFICIAL_BINS
    w = state.get("decoder.24.weight")
    if torch.is_tensor(w) and w.ndim == 2 and w.shape[0] >= 6 and (w.shape[0] - 4) % 2 == 0:
        bins = (w.shape[0] - 4) // 2
    dec = DepthDecoderLearnedCamera(num_ch_enc or ResnetEncoder().num_ch_enc, OFFICIAL_SCALES, bins)
    check_state_dict(dec, state, path)
    dec.load_state_dict(state, strict=False)
    return dec.eval()


def load_official(weights_dir: str | Path | None = None, encoder: str | Path | None = None,
                  depth: str | Path | None = None):
    """Load the released pair: (encoder, decoder, meta).  Give a folder or both files."""
    if weights_dir is not None:
        weights_dir = Path(weights_dir)
        if not weights_dir.is_dir():
            raise WeightsError(f"{weights_dir}: not a folder (expected one holding {ENCODER_FILE} and {DEPTH_FILE})")
        encoder = encoder or weights_dir / ENCODER_FILE
        depth = depth or weights_dir / DEPTH_FILE
    if encoder is None or depth is None:
        raise WeightsError(f"the official estimator needs {ENCODER_FILE} and {DEPTH_FILE} (give --weights-dir)")
    enc, meta = load_encoder(encoder)
    dec = load_decoder(depth, enc.num_ch_enc)
    meta = dict(meta, num_bins=dec.num_bins, encoder_file=str(encoder), depth_file=str(depth))
    return enc, dec, meta
