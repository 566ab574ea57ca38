"""Assembling an ``exaug.shard/1`` store (:class:`exaug.pipeline.stores.ShardStore`): its
attributes and its arrays, shared by the stages that write shards (render: synthesised views;
truth-render: ray-cast true views).  A partition saves its frames with :func:`save_render_part`,
which encodes the zarr shards that lie wholly inside them; :func:`write_shard`, in finalize, links
those and encodes the rest.  The attributes every reader may rely on are
:data:`exaug.pipeline.schemas.SHARD_ATTRS`; :func:`write_shard` refuses a shard without one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from exaug.pipeline.depth_inputs import depth_scale
from exaug.pipeline.errors import StoreError
from exaug.pipeline.runner import Stage
from exaug.pipeline.schemas import SERIES, SHARD_ATTRS
from exaug.pipeline.stores import SHARD_SCHEMA, PartShards, StoreWriter
from exaug.pipeline.truth import truth_folder


def shard_attrs(stage: Stage, es, ds, cs, camera: dict, camera_name: str | None, extra: dict) -> dict:
    """The attributes of an ``exaug.shard/1`` store written by ``stage`` from episode store ``es``,
    depth store ``ds`` and clouds store ``cs`` for target ``camera``; ``extra`` adds or overrides keys
    (the render stage's splatting ``method``, the truth-render stage's ``views``)."""
    folder = truth_folder(es)  # relative to the shard's folder, as the episode store's is to its own
    truth = None if folder is None else os.path.relpath(folder, stage.out.parent.resolve())
    attrs = {
        "camera": camera,
        "camera_name": camera_name or camera.get("name"),
        "dataset": es.attrs.get("dataset"), "format": es.attrs.get("format"), "rate": es.attrs.get("rate"),
        "robot": es.attrs.get("robot"), "pair_window": es.attrs.get("pair_window"),
        "source_camera": ds.attrs.get("camera") or es.attrs.get("camera"),
        "depth_estimator": ds.attrs.get("estimator"), "depth_metric": bool(ds.attrs.get("metric", False)),
        "depth_scale": depth_scale(stage, ds), "scale_source": ds.attrs.get("scale_source"),
        "height_band": cs.attrs.get("height_band"), "cloud_radius": cs.attrs.get("cloud_radius"),
        "cloud_reach": cs.attrs.get("cloud_reach"),
        "truth": truth, "episodes": es.attrs.get("episodes"),
        # where the inputs were, relative to the shard's folder (for `exaug inspect`)
        "inputs": {k: os.path.relpath(Path(v.path).resolve(), stage.out.parent.resolve())
                   for k, v in stage.inputs.items()},
        "fingerprint": stage.fingerprint(),
        "fingerprints": {"shard": stage.fingerprint(), **{k: v.fingerprint() for k, v in stage.inputs.items()}},
        "provenance": {"stage": stage.name, "version": stage.version, "params": stage.params},
        **extra,
    }
    return json.loads(json.dumps(attrs, default=str))


#: The per-frame image arrays of a shard store (the off-path pair only with ``attrs["offpath"]``).
SHARD_IMAGE_ARRAYS = ("image", "valid", "offpath_image", "offpath_valid")


def save_render_part(work: Path, a: int, b: int, n: int, block_frames: int, **arrays) -> None:
    """A partition's output for :func:`write_shard`, ``work/render.npz`` (render: synthesised views;
    truth-render: true views): of each of :data:`SHARD_IMAGE_ARRAYS` in ``arrays`` (frames [a, b) of
    an n-frame store), the zarr shards that lie wholly inside [a, b) encoded here
    (:class:`~exaug.pipeline.stores.PartShards`, what :func:`write_shard` would write from the same
    rows) and the rows of the others; any other array (``offpath``) whole."""
    ps = PartShards(work, a, b, n)
    left: dict[str, Any] = {k: ps.encode(f"data/{k}", v, shard_frames=block_frames) if k in SHARD_IMAGE_ARRAYS
                            else v for k, v in arrays.items()}
    np.savez(work / "render.npz", **left)
    ps.close()


def write_shard(final: Path, attrs: dict, es, cs, hw: tuple[int, int], block_frames: int, parts) -> None:
    """Write an ``exaug.shard/1`` store at ``final``: images and masks from ``parts`` (npz files with
    ``image`` (n, h, w, 3) uint8 and ``valid`` (n, h, w) bool, in frame order, together the N frames of
    ``es``), the per-frame series and episode index of ``es``, the J_geo clouds of ``cs``, ``attrs``.
    With ``attrs["offpath"]`` the parts also hold ``offpath_image``, ``offpath_valid`` and ``offpath``
    (the off-path views and their offsets, see :class:`~exaug.stages.render.RenderStage`).  The shards
    a part encoded itself (:func:`save_render_part`) are linked into place, and the clouds are copied
    file for file from ``cs`` (the same arrays): what this process encodes is the partly covered
    shards and the small per-frame series."""
    missing = [k for k in SHARD_ATTRS if k != "schema" and k not in attrs]
    if missing:  # every reader may rely on these (schemas.SHARD_ATTRS; stores.ShardStore documents them)
        raise StoreError(f"{final}: a shard needs the attributes {missing} (schemas.SHARD_ATTRS)")
    N = es.n_frames
    wr = StoreWriter(final, SHARD_SCHEMA, attrs=attrs)
    h, w = hw
    img = wr.appender("data/image", (N, h, w, 3), np.uint8, per_frame=True, shard_frames=block_frames)
    val = wr.appender("data/valid", (N, h, w), bool, per_frame=True, shard_frames=block_frames)
    offpath = bool(attrs.get("offpath"))
    if offpath:
        oimg = wr.appender("data/offpath_image", (N, h, w, 3), np.uint8, per_frame=True, shard_frames=block_frames)
        oval = wr.appender("data/offpath_valid", (N, h, w), bool, per_frame=True, shard_frames=block_frames)
        offs = []
    for f in parts:
        folder = Path(f).parent
        with np.load(f) as z:
            img.append_part(folder, z["image"])
            val.append_part(folder, z["valid"])
            if offpath:
                oimg.append_part(folder, z["offpath_image"])
                oval.append_part(folder, z["offpath_valid"])
                offs.append(z["offpath"])
    if offpath:
        wr.write("data/offpath", np.concatenate(offs) if offs else np.zeros((0, 3)))
    for key, (dt, _shape) in SERIES.items():
        if key in es.data:
            wr.write(f"data/{key}", np.asarray(es.data[key][:], dtype=dt))
        elif key == "cmd":
            wr.write("data/cmd", np.full((N, 2), np.nan))
        else:
            raise StoreError(f"{es.path}: missing data/{key}")
    wr.write("data/episode", es.episode_of(np.arange(N)).astype(np.int64))
    wr.write("meta/episode_ends", es.episode_ends)
    P = int(cs.offsets[-1])
    if not wr.copy_ragged(P, cs):  # the clouds store's files where its arrays have the shard's layout
        step = 1 << 20
        wr_src = ({"points": cs.clouds["points"][i:min(P, i + step)],
                   "weights": cs.clouds["weights"][i:min(P, i + step)]} for i in range(0, P, step))
        wr.write_ragged(P, wr_src)
    wr.write("clouds/offsets", cs.offsets)
    wr.close()
