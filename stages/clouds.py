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
    read_depth,
)
from exaug.pipeline.errors import StageError, StoreError
from exaug.pipeline.manifests import Field
from exaug.pipeline.runner import PartResult, Stage, partition_range, sha256
from exaug.pipeline.schemas import MAX_ROBOT_RADIUS, jgeo_reach, pair_window, trainer_v_max
from exaug.pipeline.stores import (
    CLOUD_CHUNK_POINTS,
    CLOUD_POINTS,
    CLOUD_SHARD_POINTS,
    CLOUD_WEIGHTS,
    CLOUDS_SCHEMA,
    DEFAULT_HEIGHT_BAND,
    EpisodeStore,
    PartShards,
    StoreWriter,
    array_spec,
)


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

    def assembly(self, results, parts, folder: Path) -> list[str]:
        """One piece per zarr shard of the ragged ``clouds/points`` and ``clouds/weights``: where a
        partition's points land is known only from every partition's point count, so those shards
        are encoded after the partitions, in parallel (:meth:`assemble`), and finalize links them.
        ``folder/layout.json``: the points in all, the shard size and each part's points; the keys
        carry its hash."""
        counts = []
        for k in parts:
            with np.load(parts[k] / "clouds.npz") as z:
                counts.append([k, int(z["counts"].sum())])
        n = sum(c for _k, c in counts)
        if n == 0:
            return []
        per = array_spec((n, 3), np.float32, True, CLOUD_SHARD_POINTS, CLOUD_CHUNK_POINTS)["shards"][0]
        body = json.dumps({"points": n, "per": per, "parts": counts}, sort_keys=True)
        (folder / "layout.json").write_text(body)
        tag = sha256(body)[:12]
        return [f"points-{s:07d}-{tag}" for s in range(-(-n // per))]

    def assemble(self, key: str, folder: Path, work: Path) -> PartResult:
        """Shard ``key`` of the ragged arrays from the parts' points (the bytes finalize would write)."""
        lay = json.loads((folder / "layout.json").read_text())
        n, per = lay["points"], lay["per"]
        s = int(key.split("-")[1])
        a, b = s * per, min(n, (s + 1) * per)
        pts = np.empty((b - a, 3), np.float32)
        wts = np.empty((b - a,), np.float32)
        off = 0
        for k, count in lay["parts"]:
            lo, hi = max(a, off), min(b, off + count)
            if lo < hi:
                with np.load(self.partial_dir / "parts" / k / "clouds.npz") as z:
                    pts[lo - a:hi - a] = z["points"][lo - off:hi - off]
                    wts[lo - a:hi - a] = z["weights"][lo - off:hi - off]
            off += count
        ps = PartShards(work, a, b, n)  # the rows it leaves (none: the piece is a whole shard) go to finalize
        kw = {"shard_frames": CLOUD_SHARD_POINTS, "chunk_frames": CLOUD_CHUNK_POINTS}
        np.savez(work / "left.npz", points=ps.encode(CLOUD_POINTS, pts, **kw),
                 weights=ps.encode(CLOUD_WEIGHTS, wts, **kw))
        ps.close()
        return PartResult(counts={"points": b - a})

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
        if self.assembled:  # the shards the assembly pieces encoded: linked
            pa, wa = w.ragged_appenders(P)
            for piece in self.assembled.values():
                with np.load(piece / "left.npz") as z:
                    pa.append_part(piece, z["points"])
                    wa.append_part(piece, z["weights"])
        else:
            w.write_ragged(P, (np.load(parts[k] / "clouds.npz") for k in parts))
        w.write("clouds/offsets", offsets)
        w.write("data/n_points", counts.astype(np.int32))
        w.write("meta/episode_ends", es.episode_ends)
        w.close()
        return {"points": P}
