"""Training pairs from shard stores: ``ShardDataset`` and its ``collate``.

The trainer's only view of the data is :class:`exaug.pipeline.stores.ShardStore`.
A sample is a pair (I_c, I_g) of target-camera views from one episode at most N_p
frames apart, the relative goal pose p_gt from odometry, a random robot (radius r_s,
angular limit w_l), I_c's cached J_geo cloud and the body height band that cloud was cut
to (the store's ``height_band`` attribute, used by J_geo and t_gt).

Sampling is a pure function of ``(seed, index)``: sample ``i`` is the same in every
process, worker count and run, which makes training resumable mid-stream and
evaluation sets reproducible.  Several stores (datasets x cameras) are mixed with
weights: a sample first picks a store with probability weight / sum(weights) (so a
small dataset is not drowned by a large one), then a current frame uniformly in that
store's split, then a goal offset k uniformly in [1, min(N_p, frames left in the
episode)].

Off-path samples (``offpath`` > 0; beyond the paper): with that probability a sample's I_c
is its frame's off-path view (``data/offpath_image``, rendered by the render stage from a
robot offset by (dx, dy, dyaw) in the recorded robot frame, ``data/offpath``: lateral offsets,
and near-contact poses with the render's ``approach``), and the goal pose and J_geo cloud are
relabelled into that offset robot frame, exactly.  A sample takes its off-path view only when
the clouds cover its collision checks from the offset origin (r_s' + |(dx, dy)| within the cut);
the draw is a pure function of ``(seed, index)`` as well.

Traversability probes (``trav_probes`` K > 0; beyond the paper): each sample also carries K
constant-velocity arcs, v ~ U(0, v_max), w ~ U(-w_l, w_l), that the trainer scores with the
traversability head against their own t_gt.  The paper's t_gt is taken at the policy's own
waypoints, which J_geo keeps clear of the cloud: on recorded (collision-free) drives t_gt = 0
almost never occurs and t never learns to fire.  Arcs that swing into walls and obstacles
give it the negatives.  Drawn from their own stream of ``(seed, index)``.

Zarr stores are opened lazily in each worker process (never pickled).  When all
images fit the per-worker cache (``cache_mb``) they are read in whole zarr shards
(blocks of frames) into an LRU cache; otherwise one frame chunk per read.  The ragged
cloud arrays are read once per worker: they may be stored as few large chunks, and a
slice of one would decode the whole chunk every time.
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from exaug.pipeline.errors import InputError, StoreError
from exaug.pipeline.stores import (
    DEFAULT_SHARD_FRAMES,
    ShardFileReader,
    ShardStore,
    jgeo_reach,
    pair_window,
    store_height_band,
    trainer_v_max,
)
from exaug.trainer.geometry import relative_pose
from exaug.trainer.loading import resize_to_input

REQUIRED_KEYS = ("data/image", "data/time", "data/pose", "data/vel", "clouds/points", "clouds/weights",
                 "clouds/offsets")


@dataclass
class ShardSource:
    """One shard store in a training mixture.

    ``weight``: relative probability of drawing a sample from this store.
    ``pair_window``: N_p override [frames]; default the store's ``pair_window`` attribute,
    else the paper's value for its dataset (12 GS / RECON, 2 KITTI).
    """

    path: Path
    weight: float = 1.0
    pair_window: int | None = None

    @classmethod
    def coerce(cls, x, base: Path | None = None) -> ShardSource:
        if isinstance(x, ShardSource):
            return x
        if isinstance(x, (str, Path)):
            x = {"path": x}
        if not isinstance(x, dict) or "path" not in x:
            raise StoreError(f"a shard source must be a path or a mapping with 'path', got {x!r}")
        p = Path(x["path"])
        if base is not None and not p.is_absolute():
            p = (base / p).resolve()
        return cls(path=p, weight=float(x.get("weight", 1.0)),
                   pair_window=int(x["pair_window"]) if x.get("pair_window") is not None else None)


class FrameReader:
    """Random single-frame reads of a per-frame zarr v3 array (``data/image``) at file speed.

    zarr-python re-reads a shard's chunk index and runs its async machinery for every
    ``array[i]`` (~4 ms a frame here): too slow for a random-access training loader.  When
    the array is laid out as :class:`~exaug.pipeline.stores.StoreWriter` writes per-frame
    arrays, this reads through :class:`~exaug.pipeline.stores.ShardFileReader` (``fast``): each
    shard's index read and verified once, then just the frame's bytes.  Any other layout falls
    back to ``array[i]``.  Both paths return the same array (tested).

    ``files``: the store's file manifest (``ShardStore.files``).  A shard file that is absent
    is read as fill values only when the manifest does not list it (zarr writes no shard
    whose frames are all fill); a listed one that has gone, a truncated one or one whose index
    or frame bytes are damaged is a :class:`StoreError` naming the store, the array and the file
    (the reader's one damage check, the same as ``ReplayStore.read_frames``).
    """

    def __init__(self, store_path: Path, name: str, array, files: dict | None = None):
        self.array = array
        self.shards = ShardFileReader.for_array(store_path, name, array, files)
        self.fast = self.shards is not None

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        if self.shards is None or not 0 <= i < self.array.shape[0]:
            return np.asarray(self.array[i])
        return self.shards.read(i, i + 1)[0]


def check_cloud_reach(ix: "_SourceIndex", largest_radius: float) -> None:
    """Refuse a shard whose J_geo clouds stop short of the collision checks this sampling asks for:
    waypoints up to a goal N_p frames ahead at v_max, for robots up to ``largest_radius`` (m).
    Points beyond the cut would be missing from J_geo and the traversability labels alike."""
    cut = ix.attrs.get("cloud_radius")
    needed = jgeo_reach(ix.pair_window, ix.v_max, ix.rate, largest_radius)
    if cut is None or float(cut) + 1e-6 < needed:
        raise InputError(ix.path, f"J_geo clouds covering {needed:.2f} m (pairs up to N_p = {ix.pair_window} frames "
                         f"apart at v_max {ix.v_max:.3g} m/s and {ix.rate:g} Hz, robots up to r_s = "
                         f"{largest_radius:g} m), they are cut at {cut} m: re-render with "
                         f"params.render.cloud_radius >= {needed:.2f}, or train with a smaller pair_window or "
                         "radius_range")


class _SourceIndex:
    """What the sampler needs of one store, read once in the main process (small arrays only)."""

    def __init__(self, src: ShardSource, split: str, holdout: float, n_steps: int):
        store = ShardStore(src.path)
        for key in REQUIRED_KEYS:
            group, name = key.split("/")
            if name not in store.root[group]:
                raise InputError(src.path, f"a shard store with '{key}' (schema exaug.shard/1), it is missing")
        self.path = src.path
        self.attrs = store.attrs
        self.dataset = str(store.attrs.get("dataset", "unknown"))
        self.rate = float(store.attrs.get("rate") or 0)
        if not self.rate > 0:
            raise InputError(src.path, "a positive 'rate' attribute (Hz) in the shard store")
        pw = src.pair_window or pair_window(store.attrs)
        if not pw or int(pw) < 1:
            raise InputError(src.path, f"a pair window (N_p) for dataset {self.dataset!r}: set 'pair_window'")
        self.pair_window = int(pw)
        self.band = store_height_band(store)
        self.weight = src.weight
        self.time = np.asarray(store.data["time"][:], np.float64)
        self.pose = np.asarray(store.data["pose"][:], np.float64)
        self.vel = np.asarray(store.data["vel"][:], np.float64)
        self.episode_ends = store.episode_ends
        self.image_shape = tuple(store.data["image"].shape[1:])
        shards = getattr(store.data["image"], "shards", None)
        self.block = int(shards[0]) if shards else DEFAULT_SHARD_FRAMES  # the writers' shard size
        n = store.n_frames
        if len(self.pose) != n or len(self.time) != n or len(store.cloud_offsets) != n + 1:
            raise InputError(src.path, f"per-frame arrays of {n} frames (episode_ends) and {n + 1} cloud offsets")
        bad = ~np.isfinite(self.pose).all(axis=1)
        if bad.any():
            raise InputError(src.path, "finite odometry poses (data/pose)", frame=int(np.argmax(bad)))
        robot = store.attrs.get("robot") or {}
        # v_max must let the policy reach goals the recording reached (schemas.trainer_v_max)
        self.v_max = trainer_v_max(robot.get("v_max"), self.vel)
        # Step time: N_s commands span the longest pair (N_p frames), so any goal of the
        # window is reachable at v <= v_max.
        self.dt = self.pair_window / (self.rate * n_steps)
        self.ranges = split_ranges(store, split, holdout)
        cand, ends = [], []
        for a, b in self.ranges:
            if b - a >= 2:
                cand.append(np.arange(a, b - 1))
                ends.append(np.full(b - 1 - a, b))
        self.cand = np.concatenate(cand) if cand else np.zeros(0, np.int64)
        self.cand_end = np.concatenate(ends) if ends else np.zeros(0, np.int64)
        self.n_points = int(store.cloud_offsets[-1])
        # what the clouds cover beyond the farthest waypoint (m): the largest r_s' + offset they serve
        cut = self.attrs.get("cloud_radius")
        self.cover = (float(cut) - jgeo_reach(self.pair_window, self.v_max, self.rate, 0.0)) if cut is not None \
            else float("inf")
        self.offpath = np.asarray(store.data["offpath"][:], np.float64) if "offpath" in store.root["data"] else None
        self.has_offpath_images = "offpath_image" in store.root["data"]


def split_ranges(store: ShardStore, split: str, holdout: float = 0.2) -> list[tuple[int, int]]:
    """Frame ranges [a, b) of a store's ``split`` ("train", "test" or "all").

    Held-out episodes: those whose ``episodes[e].split`` attribute is "test" when any
    episode says so; otherwise the last ceil(holdout * E) episodes (at least one, and at
    least one left for training); a store of one episode is split in time instead, its
    last ``holdout`` fraction of frames held out.  Pairs never cross a range boundary.
    """
    if split not in ("train", "test", "all"):
        raise StoreError(f"split must be train, test or all, got {split!r}")
    E = store.n_episodes
    bounds = [store.episode_bounds(e) for e in range(E)]
    if split == "all" or E == 0:
        return bounds
    info = store.attrs.get("episodes") or []
    labels = [str(e.get("split", "")) for e in info] if len(info) == E else []
    if "test" in labels:
        test = [lab == "test" for lab in labels]
    elif E >= 2:
        k = min(max(1, math.ceil(holdout * E)), E - 1)
        test = [e >= E - k for e in range(E)]
    else:
        a, b = bounds[0]
        cut = a + int(round((1 - holdout) * (b - a)))
        return [(a, cut)] if split == "train" else [(cut, b)]
    return [bd for bd, t in zip(bounds, test) if t == (split == "test")]


class ShardDataset(Dataset):
    """Seeded (I_c, I_g, p_gt, r_s, w_l, cloud) samples mixed from several shard stores.

    sources: shard store paths or :class:`ShardSource` (path, weight, pair_window).
    n_steps: N_s, the policy's number of velocity commands (sets the step time dt).
    length: samples per epoch (default: frames in the split, all stores).
    split / holdout: see :func:`split_ranges`.
    image_size: (w, h) [px] the images are resized to (default: the first store's size),
        so stores of different cameras can share a batch; an int is the height h, with w
        from the first store's aspect ratio (rounded to a multiple of 8 px).
    radius_range [m], w_limit_range [rad/s]: r_s and w_l are drawn uniformly from them,
        unless ``radius`` / ``w_limit`` fix them (evaluation of one robot).
    max_points: clouds larger than this are subsampled uniformly (J_geo divides by the
        masked count L, so a uniform subsample keeps its expectation).
    cache_mb: per-worker image cache.
    offpath: probability [0, 1] that a sample's I_c is its off-path view, relabelled into the
        offset frame (see the module docstring); every store needs off-path views when > 0.
    radius_trav_extra: (lo, hi) m or None: r_s' = r_s + U(lo, hi), capped at what the clouds
        cover (``radius_trav`` in the sample: the traversability head's input and t_gt's
        cylinder); None: r_s' = r_s (no ``radius_trav`` key), as in the paper.
    trav_probes: K constant-velocity probe arcs per sample for the traversability head
        (``probe_vel``; 0: none, as in the paper).  See the module docstring.
    """

    def __init__(self, sources, n_steps: int = 8, length: int | None = None, seed: int = 0, split: str = "train",
                 holdout: float = 0.2, image_size: tuple[int, int] | None = None,
                 radius_range=(0.0, 1.0), w_limit_range=(0.5, 1.5), radius: float | None = None,
                 w_limit: float | None = None, max_points: int = 4096, cache_mb: int = 512,
                 offpath: float = 0.0, radius_trav_extra=None, trav_probes: int = 0):
        self.sources = [ShardSource.coerce(s) for s in sources]
        if not self.sources:
            raise StoreError("ShardDataset needs at least one shard store")
        self.n_steps = int(n_steps)
        self.index = [_SourceIndex(s, split, holdout, self.n_steps) for s in self.sources]
        usable = [ix for ix in self.index if len(ix.cand)]
        if not usable:
            raise StoreError(f"no {split} pairs in {', '.join(str(s.path) for s in self.sources)}: "
                             "every episode of that split has fewer than 2 frames")
        w = np.array([ix.weight if len(ix.cand) else 0.0 for ix in self.index], np.float64)
        if (w < 0).any() or w.sum() <= 0:
            raise StoreError(f"shard weights must be >= 0 with a positive sum, got {w.tolist()}")
        self.probs = w / w.sum()
        self.seed = int(seed)
        self.length = int(length) if length else int(sum(len(ix.cand) + 1 for ix in usable))
        h, wd = self.index[0].image_shape[:2]
        if isinstance(image_size, (int, np.integer)) and not isinstance(image_size, bool):
            hh = int(image_size)
            self.image_size: tuple[int, int] = (max(8, int(round(hh * wd / h / 8)) * 8), hh)
        else:
            iw, ih = (int(x) for x in image_size) if image_size else (wd, h)
            self.image_size = (iw, ih)
        self.radius_range, self.w_limit_range = tuple(radius_range), tuple(w_limit_range)
        self.radius, self.w_limit = radius, w_limit
        largest = float(radius) if radius is not None else float(self.radius_range[1])
        for ix in self.index:
            check_cloud_reach(ix, largest)
        self.offpath = float(offpath)
        if not 0.0 <= self.offpath <= 1.0:
            raise StoreError(f"offpath must be a probability in [0, 1], got {offpath!r}")
        if self.offpath > 0:
            for ix in self.index:
                if ix.offpath is None or not ix.has_offpath_images or len(ix.offpath) != len(ix.pose):
                    raise InputError(ix.path, "off-path views (data/offpath_image, data/offpath: render with "
                                     "config offpath, or a table_a offpath row) for training with offpath > 0")
        self.radius_trav_extra = None if radius_trav_extra is None else tuple(float(x) for x in radius_trav_extra)
        if self.radius_trav_extra is not None and not 0 <= self.radius_trav_extra[0] <= self.radius_trav_extra[1]:
            raise StoreError(f"radius_trav_extra must be [lo, hi] with 0 <= lo <= hi, got {radius_trav_extra!r}")
        self.trav_probes = int(trav_probes)
        if self.trav_probes < 0:
            raise StoreError(f"trav_probes must be >= 0, got {trav_probes!r}")
        self.max_points = int(max_points)
        self.cache_bytes = int(cache_mb) * 2 ** 20
        # Whole-block reads pay off only when every block stays cached; otherwise random
        # access would decode a block of frames to use one.  The cache holds the blocks at the
        # policy's input size (resized once, not on every draw of a frame).
        self._block_reads = sum(len(ix.pose) * self._cached_frame_bytes(ix) for ix in self.index) <= self.cache_bytes
        self._worker_state: dict | None = None

    # -- per-process lazy state (zarr handles are never pickled) -----------------------------
    def __getstate__(self):
        d = dict(self.__dict__)
        d["_worker_state"] = None
        return d

    def _state(self):
        st = self._worker_state
        if st is None or st["pid"] != os.getpid():
            stores = [ShardStore(ix.path) for ix in self.index]
            clouds = []
            for s in stores:
                pts = np.asarray(s.clouds["points"][:], np.float32).reshape(-1, 3)
                wts = np.asarray(s.clouds["weights"][:], np.float32)
                clouds.append((pts, wts, s.cloud_offsets))
            readers = [FrameReader(ix.path, "data/image", s.data["image"], s.files)
                       for ix, s in zip(self.index, stores)]
            st = {"pid": os.getpid(), "stores": stores, "clouds": clouds, "readers": readers, "cache": OrderedDict(),
                  "bytes": 0}
            self._worker_state = st
        return st

    def _image(self, s: int, frame: int) -> np.ndarray:
        st = self._state()
        ix = self.index[s]
        if not self._block_reads:
            # The images do not fit the cache: read the one-frame chunk (no wasted decoding).
            return self._resize(st["readers"][s][frame])
        b = frame // ix.block
        key = (s, b)
        block = st["cache"].get(key)
        if block is None:
            a = b * ix.block
            raw = np.asarray(st["stores"][s].data["image"][a:min(a + ix.block, len(ix.pose))])
            block = np.stack([self._resize(f) for f in raw])
            st["cache"][key] = block
            st["bytes"] += block.nbytes
            while st["bytes"] > self.cache_bytes and len(st["cache"]) > 1:
                _, old = st["cache"].popitem(last=False)
                st["bytes"] -= old.nbytes
        else:
            st["cache"].move_to_end(key)
        return block[frame - b * ix.block]

    def _resize(self, img: np.ndarray) -> np.ndarray:
        return resize_to_input(img, self.image_size)

    def _cached_frame_bytes(self, ix) -> int:
        """Bytes of one cached frame of store ``ix``: (h, w, channels) uint8 at the input size."""
        w, h = self.image_size
        return int(h) * int(w) * int(np.prod(ix.image_shape[2:]))

    def __len__(self) -> int:
        return self.length

    def draw(self, index: int) -> tuple[int, int, int, float, float]:
        """(store, current frame, goal frame, r_s, w_l) of sample ``index``: cheap, no image reads."""
        rng = np.random.default_rng((self.seed, int(index)))
        s = int(rng.choice(len(self.index), p=self.probs))
        ix = self.index[s]
        j = int(rng.integers(len(ix.cand)))
        c, end = int(ix.cand[j]), int(ix.cand_end[j])
        k = int(rng.integers(1, min(ix.pair_window, end - 1 - c) + 1))
        r = float(rng.uniform(*self.radius_range)) if self.radius is None else float(self.radius)
        wl = float(rng.uniform(*self.w_limit_range)) if self.w_limit is None else float(self.w_limit)
        return s, c, c + k, r, wl

    def draw_extra(self, index: int, s: int, c: int, r: float) -> tuple[bool, float | None]:
        """(off-path?, r_s' or None) of sample ``index`` (store ``s``, current frame ``c``, r_s ``r``):
        its own stream of ``(seed, index)``, so the paper's samples (:meth:`draw`) are unchanged."""
        if self.offpath <= 0 and self.radius_trav_extra is None:
            return False, None
        rng = np.random.default_rng((self.seed, int(index), 2))
        u, e = rng.uniform(), rng.uniform()
        ix = self.index[s]
        rt = r
        if self.radius_trav_extra is not None:
            lo, hi = self.radius_trav_extra
            rt = max(r, min(r + lo + e * (hi - lo), ix.cover))
        off = (bool(u < self.offpath) and ix.offpath is not None
               and math.hypot(float(ix.offpath[c, 0]), float(ix.offpath[c, 1])) + max(r, rt) <= ix.cover + 1e-9)
        return off, (rt if self.radius_trav_extra is not None else None)

    def _offpath_image(self, s: int, frame: int) -> np.ndarray:
        st = self._state()
        rd = st.setdefault("offpath_readers", {})
        if s not in rd:
            store = st["stores"][s]
            rd[s] = FrameReader(self.index[s].path, "data/offpath_image", store.data["offpath_image"], store.files)
        return self._resize(rd[s][frame])

    def __getitem__(self, index: int) -> dict:
        """Sample ``index`` as a dict of tensors.

        ======================  ===============  ==================================================
        key                     shape / dtype    meaning (units, frame)
        ======================  ===============  ==================================================
        ``image_c``             (3, H, W) uint8  I_c, target-camera view, RGB (H, W = image_size);
                                                 uint8 to keep loader traffic small: the policy
                                                 scales it to [0, 1]
        ``image_g``             (3, H, W) uint8  I_g, the goal view, same episode, k frames later
        ``goal_pose``           (3,) float32     p_gt = [x m, y m, yaw rad] of I_g's robot pose in
                                                 I_c's robot frame (odometry)
        ``radius``              () float32       r_s [m], uniform in radius_range (or fixed)
        ``w_limit``             () float32       w_l [rad/s], uniform in w_limit_range (or fixed)
        ``v_max``               () float32       linear speed limit [m/s] of the store's robot
        ``dt``                  () float32       step time [s] = N_p / (rate * N_s)
        ``vel_target``          (N_s, 2) f32     recorded [v m/s, w rad/s] at each step's mid time,
                                                 0 after the goal frame's time (Imitation target)
        ``cloud_points``        (P_i, 3) f32     I_c's J_geo cloud [m] in I_c's robot frame
        ``cloud_weights``       (P_i,) f32       area weights w^g [m^2]
        ``band``                (2,) float32     body height band [lo, hi] m of the store
                                                 (its ``height_band``: the band of its clouds)
        ``source``              () int64         index of the store in ``sources``
        ``frame_c``/``frame_g`` () int64         frame indices in that store
        ``offpath``             (3,) float32     [dx m, dy m, dyaw rad] of I_c's robot in the
                                                 recorded frame (zeros: the recorded view); goal
                                                 and cloud are in that robot's frame
        ``radius_trav``         () float32       r_s' [m]: only with ``radius_trav_extra``
        ``probe_vel``           (K, N_s, 2) f32  K probe arcs [v m/s, w rad/s], constant over the
                                                 N_s steps: only with ``trav_probes`` K > 0
        ======================  ===============  ==================================================
        """
        s, c, g, r, wl = self.draw(index)
        use_off, r_t = self.draw_extra(index, s, c, r)
        ix = self.index[s]
        st = self._state()
        img_c = self._offpath_image(s, c) if use_off else self._image(s, c)
        img_g = self._image(s, g)
        goal = relative_pose(ix.pose[c], ix.pose[g])
        pts, wts, off = st["clouds"][s]
        p, q = int(off[c]), int(off[c + 1])
        cp, cw = pts[p:q], wts[p:q]
        o = ix.offpath[c] if use_off and ix.offpath is not None else np.zeros(3)
        if use_off:
            goal, cp = relabel_offpath(o, goal, cp)
        if len(cp) > self.max_points:
            sel = np.random.default_rng((self.seed, int(index), 1)).choice(len(cp), self.max_points, replace=False)
            sel.sort()
            cp, cw = cp[sel], cw[sel]
        # Imitation target: the recorded velocity at each step's mid time, zero once the goal
        # time has passed (the goal-conditioned expert stops at I_g).
        t_mid = ix.time[c] + (np.arange(self.n_steps) + 0.5) * ix.dt
        j = np.clip(np.searchsorted(ix.time[c:g + 1], t_mid, side="right") - 1, 0, g - c) + c
        vt = np.where((t_mid <= ix.time[g])[:, None], ix.vel[j], 0.0)
        vt = np.nan_to_num(vt)
        return {
            "image_c": torch.from_numpy(np.ascontiguousarray(img_c.transpose(2, 0, 1))),
            "image_g": torch.from_numpy(np.ascontiguousarray(img_g.transpose(2, 0, 1))),
            "goal_pose": torch.tensor(goal, dtype=torch.float32),
            "radius": torch.tensor(r, dtype=torch.float32),
            "w_limit": torch.tensor(wl, dtype=torch.float32),
            "v_max": torch.tensor(ix.v_max, dtype=torch.float32),
            "dt": torch.tensor(ix.dt, dtype=torch.float32),
            "vel_target": torch.tensor(vt, dtype=torch.float32),
            "cloud_points": torch.from_numpy(np.ascontiguousarray(cp)),
            "cloud_weights": torch.from_numpy(np.ascontiguousarray(cw)),
            "band": torch.tensor(ix.band, dtype=torch.float32),
            "source": torch.tensor(s, dtype=torch.int64),
            "frame_c": torch.tensor(c, dtype=torch.int64),
            "frame_g": torch.tensor(g, dtype=torch.int64),
            "offpath": torch.tensor(o, dtype=torch.float32),
            **({"radius_trav": torch.tensor(r_t, dtype=torch.float32)} if r_t is not None else {}),
            **({"probe_vel": torch.from_numpy(self.draw_probes(index, ix.v_max, wl))} if self.trav_probes else {}),
        }

    def draw_probes(self, index: int, v_max: float, w_limit: float) -> np.ndarray:
        """(K, N_s, 2) float32 probe arcs [v m/s, w rad/s] of sample ``index``: per arc v ~ U(0, v_max)
        and w ~ U(-w_l, w_l), held for the N_s steps; a pure function of ``(seed, index)``."""
        rng = np.random.default_rng((self.seed, int(index), 3))
        u = rng.uniform(size=(self.trav_probes, 2))
        vw = np.stack([v_max * u[:, 0], w_limit * (2.0 * u[:, 1] - 1.0)], axis=1)
        return np.ascontiguousarray(np.repeat(vw[:, None, :], self.n_steps, axis=1), dtype=np.float32)


def relabel_offpath(offset, goal, points):
    """The goal pose (3,) [x, y, yaw] and cloud points (P, 3) of a recorded robot frame expressed in
    the frame of a robot at ``offset`` [dx, dy, dyaw] in it (the off-path view's robot): planar rigid
    motion, heights unchanged.  Returns (goal (3,) float64, points (P, 3) float32)."""
    offset = np.asarray(offset, np.float64)
    g = relative_pose(offset, np.asarray(goal, np.float64))
    pts = np.asarray(points, np.float64)
    xy = relative_pose(offset, np.concatenate([pts[:, :2], np.zeros((len(pts), 1))], axis=1))[:, :2]
    return g, np.concatenate([xy, pts[:, 2:3]], axis=1).astype(np.float32)


def collate(samples: list[dict]) -> dict:
    """Stack samples into a batch; pad the ragged clouds.

    Adds ``cloud_valid`` (B, P) bool, False on padding; ``cloud_points`` becomes (B, P, 3)
    and ``cloud_weights`` (B, P) with P the largest cloud of the batch (at least 1, so a
    batch of empty clouds still has a well-formed, all-invalid tensor).
    """
    out = {}
    for k in samples[0]:
        if k in ("cloud_points", "cloud_weights"):
            continue
        out[k] = torch.stack([s[k] for s in samples])
    n = [len(s["cloud_points"]) for s in samples]
    P = max(max(n), 1)
    B = len(samples)
    pts = torch.zeros(B, P, 3)
    wts = torch.zeros(B, P)
    valid = torch.zeros(B, P, dtype=torch.bool)
    for i, s in enumerate(samples):
        pts[i, :n[i]] = s["cloud_points"]
        wts[i, :n[i]] = s["cloud_weights"]
        valid[i, :n[i]] = True
    out.update(cloud_points=pts, cloud_weights=wts, cloud_valid=valid)
    return out


#: Frames per store averaged into :func:`coverage_mask` (evenly spaced over its training split).
COVERAGE_FRAMES = 64
#: A pixel belongs to the coverage mask when it received colour in at least this share of frames.
COVERAGE_THRESHOLD = 0.5


def coverage_mask(ds: ShardDataset, frames: int = COVERAGE_FRAMES,
                  threshold: float = COVERAGE_THRESHOLD) -> np.ndarray | None:
    """The training coverage mask of ``ds``'s camera: (h, w) bool at ``ds.image_size``.

    Per store (of positive weight) the mean of ``data/valid`` over ``frames`` frames evenly
    spaced in its split, resized (INTER_AREA) to the policy's input size and thresholded; the
    mask is the union over stores.  Renders leave the pixels without depth black (GS about
    50 % covered, RECON 16 %, KITTI 3 %), so a policy learns only from pixels some store
    covers; inference multiplies its inputs by this mask, as the authors' node multiplies by
    its lens mask.  A union and not the mixture's mean: on the demo's spherical shards the
    mean of three equally weighted stores passes 0.5 only where RECON is covered (16 % of the
    image), which would hide most of what the GS views taught.  None when a store has no
    ``data/valid``."""
    w, h = ds.image_size
    out = np.zeros((h, w), bool)
    for ix, p in zip(ds.index, ds.probs):
        if p <= 0:
            continue
        store = ShardStore(ix.path)
        if "valid" not in store.data:
            return None
        idx = np.concatenate([np.arange(a, b) for a, b in ix.ranges]) if ix.ranges else np.zeros(0, np.int64)
        if not len(idx):
            continue
        pick = idx[np.unique(np.linspace(0, len(idx) - 1, min(frames, len(idx))).round().astype(np.int64))]
        mean = np.mean([np.asarray(store.data["valid"][int(i)], np.float32) for i in pick], axis=0)
        if mean.shape != (h, w):
            mean = cv2.resize(mean, (w, h), interpolation=cv2.INTER_AREA)
        out |= mean >= threshold
    return out


def conditioning_range(ds: ShardDataset, radius_range, w_limit_range) -> dict:
    """What the policy was conditioned on in training: per store its v_max [m/s], dt [s], the
    reach input v_max·dt·N_s [m] and its sampling probability; and the uniform ranges of r_s
    [m] and ω_l [rad/s].  The closed loop feeds values from here (navigation/trained_policy.py)."""
    stores = [{"dataset": ix.dataset, "path": str(ix.path), "v_max": float(ix.v_max), "dt": float(ix.dt),
               "reach": float(ix.v_max * ix.dt * ds.n_steps), "weight": float(p)}
              for ix, p in zip(ds.index, ds.probs)]
    return {"n_steps": int(ds.n_steps), "stores": stores, "radius": [float(x) for x in radius_range],
            "w_limit": [float(x) for x in w_limit_range]}
