"""The ``clouds`` stage: J_geo clouds of every source frame, computed once per depth store.

Input: an episode store (``exaug.episodes/1``) and its depth store
(``exaug.depth/1``).  Output: a clouds store (``exaug.clouds/1``)::

    clouds/points    (P, 3) float32   robot frame of the frame's own pose, m: the
                                      frame's back-projected points in the collision
                                      height band and within the cloud radius
    clouds/weights   (P,) float32     area weights w^g, m^2 (backproject.area_weights)
    clouds/offsets   (N+1,) int64     frame i's points: [offsets[i], offsets[i+1])
    data/n_points    (N,) int32       points per frame
    meta/episode_ends (E,) int64      copied from the episode store

    attrs: schema, dataset, depth_estimator, depth_metric, depth_scale, camera
           (the back-projection camera), height_band [lo, hi] m, cloud_radius m,
           fingerprints {episodes, depth}, provenance

The clouds depend on depth and the source camera only, never on a target
camera: every render stage copies them into its shards.  Partitions are blocks
of ``block_frames`` frames.

The stage shares its params with ``render`` (a run manifest's ``params.render``
configures both); it keeps, and fingerprints, only the ones that change clouds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from exaug.pipeline.depth_inputs import (
    BACKPROJECT_PARAMS,
    depth_scale,
    drop_unset,
    episode_segments,
    frame_partitions,
    open_inputs,
    partition_range,
    read_depth,
)
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.manifests import Field
from exaug.pipeline.runner import PartResult, Stage
from exaug.pipeline.schemas import MAX_ROBOT_RADIUS, jgeo_reach, pair_window, trainer_v_max
from exaug.pipeline.stores import CLOUDS_SCHEMA, DEFAULT_HEIGHT_BAND, EpisodeStore, StoreWriter


def _band_check(x):
    return None if x[0] < x[1] else f"[low, high] with low < high, got {x!r}"


#: Params of the clouds stage: the shared back-projection params, and the J_geo cloud's own.
#: A run manifest sets all of them in ``params.render`` (the plan routes them here).
CLOUD_PARAMS: dict[str, Field] = {
    **BACKPROJECT_PARAMS,
    "height_band": Field("list[float]", default=list(DEFAULT_HEIGHT_BAND), length=2, check=_band_check),
    # m; default schemas.jgeo_reach: the farthest waypoint the trainer asks for + the largest r_s
    "cloud_radius": Field("float"),
    "pair_window": Field("int", check=lambda x: None if x > 0 else "a positive number of frames"),  # default: the store's N_p
    "max_robot_radius": Field("float", default=MAX_ROBOT_RADIUS),
    "area_max_step": Field("float", default=0.5),
}


def cloud_reach(params: dict, es: EpisodeStore) -> dict:
    """The J_geo cloud radius [m] and what it covers: {radius, pair_window, v_max, rate,
    max_robot_radius}, recorded in the clouds' and every shard's ``cloud_reach`` attribute (the
    trainer checks its own sampling against it)."""
    rate = es.attrs.get("rate")
    pw = params.get("pair_window") or pair_window(es.attrs)
    if not rate or not pw:
        raise StoreError(f"{es.path}: needs attrs rate and pair_window (or a format with a default N_p) to size "
                         "the J_geo cloud radius (or give params.render.cloud_radius)")
    v_max = trainer_v_max((es.attrs.get("robot") or {}).get("v_max"), es.data["vel"][:])
    reach = {"pair_window": int(pw), "v_max": v_max, "rate": float(rate),
             "max_robot_radius": float(params["max_robot_radius"])}
    needed = jgeo_reach(**reach)
    radius = float(params["cloud_radius"]) if params.get("cloud_radius") is not None else needed
    return {"radius": radius, **reach}


class CloudStage(Stage):
    """episodes + depth -> exaug.clouds/1 (see the module docstring)."""

    name = "clouds"
    version = "3"  # 3: rays from the render kernel, area weights in a fixed order (the same bits on every CPU)
    PARAMS = CLOUD_PARAMS

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params = drop_unset(self.params)

    def _n_frames(self) -> int:
        es = EpisodeStore(self.inputs["episodes"].path)
        return es.n_frames

    def partitions(self) -> list[str]:
        return frame_partitions(self, self._n_frames(), self.params["block_frames"])

    def process(self, key: str, work: Path) -> PartResult:
        import torch  # lazy: loads torch

        from exaug.pipeline.backproject import jgeo_cloud, robot_points  # lazy: loads torch

        es, ds = open_inputs(self)
        scale = depth_scale(self, ds)
        radius = cloud_reach(self.params, es)["radius"]
        band = tuple(self.params["height_band"])
        a, b = partition_range(key)
        depth = read_depth(ds, a, b, scale)
        pts_all, w_all, counts = [], [], []
        with torch.no_grad():
            for e, s, t in episode_segments(es, a, b):
                cam = ds.backprojection_camera(es, e)
                for c0 in range(s, t, 64):
                    c1 = min(t, c0 + 64)
                    pts, valid = robot_points(torch.from_numpy(depth[c0 - a:c1 - a]), cam,
                                              rel_jump=self.params["flying_rel_jump"],
                                              ratio=self.params["flying_ratio"],
                                              max_incidence_deg=self.params.get("max_incidence_deg"))
                    for p, w in jgeo_cloud(pts, valid, radius, band, self.params["area_max_step"]):
                        pts_all.append(p)
                        w_all.append(w)
                        counts.append(len(p))
        np.savez(work / "clouds.npz",
                 points=np.concatenate(pts_all) if pts_all else np.zeros((0, 3), np.float32),
                 weights=np.concatenate(w_all) if w_all else np.zeros((0,), np.float32),
                 counts=np.asarray(counts, dtype=np.int64))
        return PartResult(counts={"frames_in": b - a, "frames_out": b - a, "points_out": int(sum(counts))})

    def finalize(self, results, parts, final: Path) -> dict:
        es, ds = open_inputs(self)
        counts = []
        for k in parts:
            with np.load(parts[k] / "clouds.npz") as z:
                counts.append(z["counts"])
        counts = np.concatenate(counts) if counts else np.zeros(0, np.int64)
        if len(counts) != es.n_frames:
            raise StageError(f"{self.label}: parts cover {len(counts)} frames, expected {es.n_frames}")
        offsets = np.zeros(len(counts) + 1, np.int64)
        np.cumsum(counts, out=offsets[1:])
        P = int(offsets[-1])
        attrs = {
            "dataset": es.attrs.get("dataset"), "depth_estimator": ds.attrs.get("estimator"),
            "depth_metric": bool(ds.attrs.get("metric", False)), "depth_scale": depth_scale(self, ds),
            "camera": ds.attrs.get("camera") or es.attrs.get("camera"),
            "height_band": list(self.params["height_band"]), "cloud_radius": cloud_reach(self.params, es)["radius"],
            "cloud_reach": cloud_reach(self.params, es),
            "fingerprints": {"clouds": self.fingerprint(), "episodes": self.inputs["episodes"].fingerprint(),
                             "depth": self.inputs["depth"].fingerprint()},
            "fingerprint": self.fingerprint(),
            "provenance": {"stage": self.name, "version": self.version, "params": self.params},
        }
        w = StoreWriter(final, CLOUDS_SCHEMA, attrs=json.loads(json.dumps(attrs)))
        w.write_ragged(P, (np.load(parts[k] / "clouds.npz") for k in parts))
        w.write("clouds/offsets", offsets)
        w.write("data/n_points", counts.astype(np.int32))
        w.write("meta/episode_ends", es.episode_ends)
        w.close()
        return {"points": P}
