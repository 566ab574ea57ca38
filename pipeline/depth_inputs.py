"""The (episodes, depth) input pair of the clouds and render stages, and the params they share.

Both stages back-project the same depth with the same camera and the same flying-pixel
test, so these params are declared once (:data:`BACKPROJECT_PARAMS`) and a run manifest
sets them once, in ``params.render``; the plan hands them to both stages.
"""

from __future__ import annotations

import numpy as np

from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.manifests import Field
from exaug.pipeline.render_defaults import FLYING_RATIO, FLYING_REL_JUMP
from exaug.pipeline.runner import frame_blocks, frame_range_key
from exaug.pipeline.stores import DEFAULT_SHARD_FRAMES, DepthStore, EpisodeStore, ReplayStore

#: Back-projection params shared by the clouds and render stages.
BACKPROJECT_PARAMS: dict[str, Field] = {
    # metres per depth unit, for a depth store that is not metric (refused without it)
    "depth_scale": Field("float", check=lambda x: None if x > 0 else f"a positive number, got {x!r}"),
    # backproject.flying_pixels: a pixel whose depth jumps by more than rel_jump of its own
    # depth from a neighbour, ratio times more than on its other side, is a flying pixel
    "flying_rel_jump": Field("float", default=FLYING_REL_JUMP),
    "flying_ratio": Field("float", default=FLYING_RATIO),
    # degrees: rays further off their lens's axis give no point (z-depth is ill-conditioned near
    # 90 deg); unset: render_defaults.MAX_INCIDENCE_DEG (80), and then absent from the stage's params,
    # so the stages' fingerprints are those of runs made before the setting
    "max_incidence_deg": Field("float", check=lambda x: None if 0 < x < 90 else f"degrees in (0, 90), got {x!r}"),
    # partitioning: frames per partition (= frames per zarr shard of the outputs)
    "block_frames": Field("int", default=DEFAULT_SHARD_FRAMES, check=lambda x: None if x > 0 else "a positive integer"),
}


#: Back-projection params that are left out of a stage's params (and fingerprint) when unset.
ABSENT_UNLESS_SET = ("max_incidence_deg",)


def drop_unset(params: dict) -> dict:
    """``params`` without the :data:`ABSENT_UNLESS_SET` keys that are None (a stage's fingerprint is
    then the one it had before the setting existed)."""
    return {k: v for k, v in params.items() if not (k in ABSENT_UNLESS_SET and v is None)}


def open_inputs(stage) -> tuple[EpisodeStore, DepthStore]:
    """Open and cross-check the episode and depth stores of a clouds/render stage."""
    for name in ("episodes", "depth"):
        if name not in stage.inputs:
            raise StageError(f"{stage.label}: missing input '{name}'")
    es = EpisodeStore(stage.inputs["episodes"].path)
    ds = DepthStore(stage.inputs["depth"].path)
    if ds.n_frames != es.n_frames or not np.array_equal(ds.episode_ends, es.episode_ends):
        raise StoreError(f"{ds.path}: depth store has {ds.n_frames} frames in {ds.n_episodes} episodes, "
                         f"the episode store {es.path} has {es.n_frames} in {es.n_episodes}: not the same frames")
    return es, ds


def depth_scale(stage, ds: DepthStore) -> float:
    """The factor that makes the store's depth metres; refuses non-metric depth without one."""
    given = stage.params.get("depth_scale")
    if ds.attrs.get("metric", False):
        return float(given) if given is not None else 1.0
    if given is None:
        raise StageError(
            f"{ds.path}: depth is not metric (estimator {ds.attrs.get('estimator')!r}, scale: "
            f"{ds.attrs.get('scale_source')!r}); geometry in wrong units would put robots and obstacles in the "
            f"wrong places.  Give params.render.depth_scale (metres per depth unit) or use a metric estimator")
    return float(given)


def frame_partitions(stage, n: int, default: int) -> list[str]:
    """Partition keys ``frames-AAAAAAA-BBBBBBB`` of the frame-range stages (depth, clouds, render):
    [A, B) ranges of at most ``stage.partition_frames`` frames (``--partition-frames``; unset:
    ``default``, the stage's zarr shard size) covering [0, n), episodes regardless.

    The partition size is scheduling, not content: it is not a param (not in the fingerprint), and
    every stage's finalize appends the parts in frame order through appenders that write whole zarr
    shards, so the store's bytes are the same for any size.  The key names its range, so parts of a
    killed run with another size are never mistaken for this run's (they are recomputed)."""
    if n == 0:  # else an empty store would fail later on a derived value (its rate, its pair window)
        raise StageError(f"{stage.label}: {stage.inputs['episodes'].path} holds no frames: ingest skipped or "
                         "cleaned away every frame of its sources (its _stage.json lists why)")
    size = int(getattr(stage, "partition_frames", None) or default)
    if size <= 0:
        raise StageError(f"{stage.label}: partition size must be a positive number of frames, got {size}")
    return [frame_range_key(a, b) for a, b in frame_blocks(n, size)]


def read_depth(ds: DepthStore, a: int, b: int, scale: float) -> np.ndarray:
    """(b - a, H, W) float32 metric z-depth of frames [a, b)."""
    d = ds.read_frames("depth", a, b)
    if d.dtype == np.float16 and d.dtype.isnative:  # torch converts with the CPU's F16C, numpy per element
        import torch  # lazy: loads torch

        d = torch.from_numpy(d).to(torch.float32).numpy()
    else:
        d = d.astype(np.float32)
    if scale != 1.0:
        d = d * np.float32(scale)
    return d


def episode_segments(es: ReplayStore, a: int, b: int) -> list[tuple[int, int, int]]:
    """Split global frames [a, b) into (episode, start, end) runs."""
    out = []
    i = a
    while i < b:
        e = int(es.episode_of(np.array([i]))[0])
        end = min(b, int(es.episode_ends[e]))
        out.append((e, i, end))
        i = end
    return out
