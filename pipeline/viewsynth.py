"""View synthesis of whole frames: robot-frame clouds rendered into a target camera.

The reusable core of the render stage (and of the fidelity check and the simulator's
pictures): mount to mount, projection with the target's model, the splat
(:mod:`exaug.pipeline.splat`), lens by lens for a dual-fisheye target.  Frames:
points in the robot frame (x forward, y left, z up), metres; images RGB uint8 HWC.

:func:`render_frames` renders clouds; :func:`synthesize` is the render stage's whole
per-frame work from source depth and images (back-projection included), on the CPU in one
compiled pass per frame (``splat_kernel.synth_cpu``: the definition of the rendered bytes,
the same on every CPU; the torch functions do the same maths on CUDA and without a C
compiler, within a tolerance); :func:`render_range` is the stage's work on a partition of stores.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from exaug.pipeline.manifests import PAPER_TARGET_CAMERAS, load_camera, shipped_manifest, validate_camera
from exaug.pipeline.render_defaults import (
    FILL_MIN_NEIGHBOURS,
    FLYING_RATIO,
    FLYING_REL_JUMP,
    MAX_FILL_DISTANCE,
    VISIBILITY_RADIUS,
    VISIBILITY_TOL,
)


def target_lenses(camera):
    """[(lens camera, (H, W) bool tensor mask of the pixels it owns)] of a target camera.

    A ``dual_fisheye`` camera gives its two Kannala-Brandt lenses (full-image pixel
    coordinates), each owning the valid pixels nearer its own lens centre; any other
    camera is one lens owning its valid pixels.  The masks are the render kernel's
    (``splat_kernel.unit_rays_cpu``, the same on every CPU) when it is built, else torch's."""
    import torch  # lazy: loads torch

    from exaug.pipeline import splat_kernel  # lazy: loads torch

    def valid(lens):
        if splat_kernel.available():
            return torch.from_numpy(splat_kernel.unit_rays_cpu(lens)[1])
        return lens.valid_mask()

    if camera.model != "dual_fisheye":
        return [(camera, valid(camera))]
    front = torch.from_numpy(camera.front_pixels())
    f, r = camera.lens("front"), camera.lens("rear")
    return [(f, valid(f) & front), (r, valid(r) & torch.logical_not(front))]


def lens_keys(points, ok, lens):
    """(B, N, 3) float32 robot-frame points and (B, N) validity -> target pixels (B, N, 2)
    float32 and splat keys (B, N) float32: the range from the lens's optical centre [m],
    NaN where the point is invalid or the lens does not see it.  On the device of ``points``."""
    import torch  # lazy: loads torch

    T = lens.optical_from_robot.to(device=points.device, dtype=torch.float32)
    px, py, pz = points[..., 0], points[..., 1], points[..., 2]
    # the render kernel's order, one rounding per operation (a matmul and torch's fused norm round
    # by CPU), so that the points and keys are the kernel's bits and the z-buffer picks the same
    # winners; the square root in float64, rounded once to float32: torch's vectorised float32
    # sqrt is not correctly rounded (it differed from IEEE's in 878 of 2,600 keys of one test)
    P = torch.stack([((T[r, 0] * px + T[r, 1] * py) + T[r, 2] * pz) + T[r, 3] for r in range(3)], dim=-1)
    uv, vis = lens.project(P)
    X, Y, Z = P[..., 0], P[..., 1], P[..., 2]
    rng = torch.sqrt(((X * X + Y * Y) + Z * Z).double()).float()
    key = torch.where(vis & ok, rng, torch.full_like(rng, float("nan")))
    return uv, key


def render_frames(points, colors, valid, camera, method: str = "paper", fill_holes: bool = True,
                  max_fill_distance: int = MAX_FILL_DISTANCE, fill_min_neighbours: int = FILL_MIN_NEIGHBOURS, lenses=None,
                  visibility_radius: int = VISIBILITY_RADIUS, visibility_tol: float = VISIBILITY_TOL):
    """Render robot-frame clouds into a target camera.

    Args:
        points: (B, H, W, 3) or (B, N, 3) float32 robot frame [m] (NaN = no point).
        colors: matching (..., 3) float, 0-255.
        valid: matching (B, H, W) / (B, N) bool.
        camera: the target ``Camera`` (its mount places it on the robot).  The work runs on the
            device of ``points`` (CUDA: the splat's torch backend, the same bits as the CPU kernel;
            the projection's float64 arithmetic may differ in the last bits from the CPU's).
        lenses: ``target_lenses(camera)``, to reuse across calls.
        visibility_radius, visibility_tol: the paper variant's see-through test
            (``pipeline.splat``, step 2b).
    Returns:
        images (B, h, w, 3) uint8 numpy, valid (B, h, w) bool numpy.
    """
    import torch  # lazy: loads torch

    from exaug.pipeline.splat import splat  # lazy: loads torch

    B = points.shape[0]
    pts = points.reshape(B, -1, 3).float()
    col = colors.reshape(B, -1, colors.shape[-1]).float()
    ok = valid.reshape(B, -1)
    h, w = camera.height, camera.width
    out = torch.zeros(B, 3, h, w, device=pts.device)
    outv = torch.zeros(B, h, w, dtype=torch.bool, device=pts.device)
    lenses = lenses or target_lenses(camera)
    for lens, mask in lenses:
        uv, key = lens_keys(pts, ok, lens)
        img, v = splat(uv, key, col, h, w, method=method, fill_holes=fill_holes,
                       max_fill_distance=max_fill_distance, fill_min_neighbours=fill_min_neighbours, mask=mask,
                       visibility_radius=visibility_radius, visibility_tol=visibility_tol)
        if len(lenses) == 1:  # one lens owns every pixel: no sum (the same values)
            out, outv = img, v
        else:
            out += img
            outv |= v
    imgs = out.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1).cpu().numpy()
    return imgs, outv.cpu().numpy()


def synthesize(depth, rgb, source, camera, method: str = "paper", fill_holes: bool = True,
               max_fill_distance: int = MAX_FILL_DISTANCE, fill_min_neighbours: int = FILL_MIN_NEIGHBOURS, lenses=None, visibility_radius: int = VISIBILITY_RADIUS,
               visibility_tol: float = VISIBILITY_TOL, *, sky_depth: float | None = None, remove_flying: bool = True,
               rel_jump: float = FLYING_REL_JUMP, ratio: float = FLYING_RATIO, max_incidence_deg: float | None = None,
               backend: str = "auto"):
    """The render stage's per-frame work: source depth and image -> target images.

    ``backproject.colored_cloud`` (flying-pixel mask, ``sky_depth``, ``max_incidence_deg``) through
    the ``source`` camera, then :func:`render_frames` into ``camera``; the same arguments as those two.

    Args:
        depth: (B, H, W) z-depth of the source camera [m], tensor (its device is where torch runs).
        rgb: (B, H, W, 3) uint8 tensor, the source images.
        backend: "kernel" (``splat_kernel.synth_cpu``: the whole chain in one compiled pass per
            frame; the definition of the rendered bytes), "torch" (those two functions, any
            device; within ``splat_kernel.TORCH_UV_TOLERANCE_PX`` of the kernel's pixel
            coordinates) or "auto" (the kernel for CPU tensors when it is built, else torch).
    Returns:
        images (B, h, w, 3) uint8 numpy, valid (B, h, w) bool numpy.
    """
    import torch  # lazy: loads torch

    from exaug.pipeline import splat_kernel  # lazy: loads torch
    from exaug.pipeline.splat import _vis_factor  # lazy: loads torch

    if backend not in ("auto", "torch", "kernel"):
        raise ValueError(f"backend must be 'auto', 'torch' or 'kernel', got {backend!r}")
    if method not in ("paper", "nearest"):
        raise ValueError(f"method must be 'paper' or 'nearest', got {method!r}")
    if int(visibility_radius) < 0 or not visibility_tol >= 0:
        raise ValueError(f"visibility_radius must be >= 0 and visibility_tol >= 0, got {visibility_radius}, "
                         f"{visibility_tol}")
    lenses = lenses or target_lenses(camera)
    if backend != "torch":
        d = depth if isinstance(depth, torch.Tensor) else torch.as_tensor(np.asarray(depth))
        c = rgb if isinstance(rgb, torch.Tensor) else torch.as_tensor(np.asarray(rgb))
        why = _kernel_refusal(d, c, source, lenses)
        if why is None and not splat_kernel.available():
            why = f"the render kernel is not available: {splat_kernel.build_error()}"
        if why is None:
            return splat_kernel.synth_cpu(
                d, c, source, lenses, camera.height, camera.width, method == "paper", fill_holes, max_fill_distance,
                fill_min_neighbours, int(visibility_radius), _vis_factor(visibility_tol), flying=remove_flying,
                rel_jump=rel_jump, ratio=ratio, sky_depth=sky_depth, max_incidence_deg=max_incidence_deg)
        if backend == "kernel":
            raise ValueError(f"backend='kernel': {why}")
    from exaug.pipeline.backproject import colored_cloud  # lazy: loads torch

    pts, col, ok = colored_cloud(depth, rgb, source, sky_depth=sky_depth, remove_flying=remove_flying,
                                 rel_jump=rel_jump, ratio=ratio, max_incidence_deg=max_incidence_deg)
    return render_frames(pts, col, ok, camera, method, fill_holes, max_fill_distance, fill_min_neighbours,
                         lenses=lenses, visibility_radius=visibility_radius, visibility_tol=visibility_tol)


def _kernel_refusal(depth, rgb, source, lenses) -> str | None:
    """Why ``synthesize`` cannot use the kernel for these inputs (None: it can)."""
    import torch  # lazy: loads torch

    if depth.device.type != "cpu" or rgb.device.type != "cpu":
        return "CPU tensors only"
    if depth.ndim != 3 or tuple(depth.shape[1:]) != (source.height, source.width):
        return f"depth must be (B, {source.height}, {source.width}), got {tuple(depth.shape)}"
    if rgb.dtype != torch.uint8 or tuple(rgb.shape) != tuple(depth.shape) + (3,):
        return f"rgb must be uint8 (B, H, W, 3) matching depth, got {rgb.dtype} {tuple(rgb.shape)}"
    if not depth.is_floating_point():
        return f"depth must be floating point, got {depth.dtype}"
    if depth.shape[1] * depth.shape[2] * 3 >= 1 << 31:
        return "too many source pixels per frame"
    return None


def offpath_offsets(frames, lateral: float, yaw: float, seed: int = 0) -> np.ndarray:
    """Off-path offsets (n, 3) [dx = 0 m, dy m, dyaw rad] of global frame indices ``frames``: the
    pose of the robot whose camera an off-path view is rendered from, in the recorded robot frame
    (x forward, y left; yaw counter-clockwise).  dy ~ U(-lateral, lateral), dyaw ~ U(-yaw, yaw),
    drawn from ``(seed, frame)`` alone: the same for a frame in every partition, process and run."""
    out = np.zeros((len(frames), 3))
    for k, f in enumerate(frames):
        rng = np.random.default_rng((int(seed), 0x0FF9A7, int(f)))
        out[k, 1] = rng.uniform(-lateral, lateral)
        out[k, 2] = rng.uniform(-yaw, yaw)
    return out


#: ``approach_gap``'s default [lo, hi] m: how far short of the nearest cloud point an approach view's
#: robot stops (below the robot radius: in contact; above it: about to be).
APPROACH_GAP = (0.1, 0.6)
#: ``approach_cone``'s default [rad]: the nearest point is sought within +-this of the recorded heading,
#: where the closed loop meets its obstacles (driving on) and the source camera saw them best.
APPROACH_CONE = 0.8
#: ``approach_reach``'s default [m]: the farthest an approach view's robot moves from the recorded
#: pose.  The trainer uses an off-path view only where the clouds cover r_s' from it (by default
#: 1.0 m beyond the farthest waypoint), so a longer move would serve almost no sample.
APPROACH_REACH = 0.6


def approach_offsets(frames, offsets: np.ndarray, cloud_points, cloud_offsets, share: float,
                     gap=APPROACH_GAP, yaw: float = 0.4, seed: int = 0, cone: float = APPROACH_CONE,
                     reach: float = APPROACH_REACH) -> np.ndarray:
    """Near-contact off-path offsets: ``offsets`` (n, 3) (:func:`offpath_offsets` of global frame
    indices ``frames``) with a ``share`` of them replaced by the pose ``g`` ~ U(``gap``) m short of the
    frame's nearest J_geo cloud point within +-``cone`` rad of its heading (planar distance; only
    points farther than ``g`` and at most ``reach`` + ``g``), facing it within +-``yaw``/2: the views
    of a robot about to touch, or touching, an obstacle, which a recorded (collision-free) drive
    never contains.  ``cloud_points`` (P, 3) and ``cloud_offsets``
    (n + 1,) hold the frames' clouds in their robot frames (a clouds store's rows for ``frames``,
    offsets relative to the first).  A frame without such a point keeps its lateral offset.
    Drawn from ``(seed, frame)`` (its own stream); scalar libm atan2 and IEEE square roots, so the
    offsets, and the rendered bytes, do not depend on the CPU.  Returns a new (n, 3) array."""
    out = np.array(offsets, np.float64, copy=True)
    lo, hi = (float(g) for g in gap)
    slope = math.tan(cone)
    for k, f in enumerate(frames):
        rng = np.random.default_rng((int(seed), 0xA99C, int(f)))
        u, ug, uy = rng.uniform(size=3)
        if u >= share:
            continue
        g = lo + ug * (hi - lo)
        xy = np.asarray(cloud_points[int(cloud_offsets[k]):int(cloud_offsets[k + 1]), :2], np.float64)
        d = np.sqrt(xy[:, 0] * xy[:, 0] + xy[:, 1] * xy[:, 1])
        # within the cone: x > 0 and |y| <= x tan(cone), exact comparisons (no per-point atan2)
        far = np.flatnonzero((d > g) & (d <= g + reach) & (xy[:, 0] > 0)
                             & (np.abs(xy[:, 1]) <= xy[:, 0] * slope))
        if not len(far):
            continue
        i = int(far[np.argmin(d[far])])
        px, py, di = float(xy[i, 0]), float(xy[i, 1]), float(d[i])
        t = (di - g) / di
        out[k] = (px * t, py * t, math.atan2(py, px) + (uy - 0.5) * yaw)
    return out


def offset_lenses(lenses, offset):
    """``lenses`` (``target_lenses``) of a camera on a robot at planar ``offset`` [dx, dy, dyaw]
    in the recorded robot frame: each lens mount becomes T(offset) @ mount (the lens masks are
    the same: they depend on the intrinsics only).  Portable sin/cos and a fixed-order product, so
    the mounts, and the rendered bytes, do not depend on the CPU."""
    from exaug.pipeline.cameras import _compose, _rz  # lazy: loads torch

    dx, dy, dyaw = (float(v) for v in offset)
    T = np.eye(4)
    T[:3, :3] = _rz(dyaw)
    T[:2, 3] = (dx, dy)
    return [(lens._replace(mount=_compose(T, lens.mount.numpy())), mask) for lens, mask in lenses]


def source_rgb(es, a: int, b: int, size_hw) -> np.ndarray:
    """RGB frames [a, b) at the depth images' size (cv2 INTER_AREA when they differ)."""
    rgb = es.read_frames("rgb", a, b)
    h, w = size_hw
    if rgb.shape[1:3] != (h, w):
        import cv2  # lazy: loads cv2

        rgb = np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in rgb])
    return rgb


def render_range(es, ds, a: int, b: int, scale: float, target, lenses=None, *, method: str = "paper",
                 max_fill_distance: int = MAX_FILL_DISTANCE, fill_min_neighbours: int = FILL_MIN_NEIGHBOURS, visibility_radius: int = VISIBILITY_RADIUS,
                 visibility_tol: float = VISIBILITY_TOL, sky: bool = True, rel_jump: float = FLYING_REL_JUMP, ratio: float = FLYING_RATIO,
                 batch: int = 16, device: str = "cpu", offsets: np.ndarray | None = None,
                 max_incidence_deg: float | None = None):
    """Frames [a, b) of episode store ``es`` rendered into ``target`` from depth store ``ds``
    (metres = stored value * ``scale``): the render stage's work on a partition.

    Reads the depth once and the images ``batch`` frames at a time, back-projects each episode's
    frames through its own source camera (``ds.backprojection_camera``) and runs :func:`synthesize`
    (hole filling on; ``sky``: NaN depth inside the lens at ``backproject.SKY_DEPTH``;
    ``max_incidence_deg``: the back-projection's incidence limit, None its default) on ``device``.
    Returns images (b - a, h, w, 3) uint8 and valid (b - a, h, w) bool, numpy.

    ``offsets`` (b - a, 3) [dx, dy, dyaw]: render frame i from a robot at ``offsets[i]`` in its
    recorded robot frame instead (the off-path views, :func:`offpath_offsets`; one frame a call)."""
    import torch  # lazy: loads torch

    from exaug.pipeline.backproject import SKY_DEPTH  # lazy: loads torch
    from exaug.pipeline.depth_inputs import episode_segments, read_depth  # lazy: loads numcodecs, zarr

    lenses = lenses or target_lenses(target)
    images = np.zeros((b - a, target.height, target.width, 3), np.uint8)
    valid = np.zeros((b - a, target.height, target.width), bool)
    with torch.no_grad():
        for e, s, t in episode_segments(es, a, b):
            cam = ds.backprojection_camera(es, e)
            for c0 in range(s, t, batch):
                c1 = min(t, c0 + batch)
                # read batch by batch: a partition's float32 depth (54 MB for 256 416x128 frames)
                # would leave the cache before synthesis reached it
                depth = read_depth(ds, c0, c1, scale)
                rgb = torch.from_numpy(source_rgb(es, c0, c1, depth.shape[1:])).to(device)
                d = torch.from_numpy(depth).to(device)
                # on the CPU: back-projection, projection and splat in one compiled pass per frame
                # (the render kernel; torch's colored_cloud + render_frames elsewhere)
                kw = dict(sky_depth=SKY_DEPTH if sky else None, rel_jump=rel_jump, ratio=ratio,
                          max_incidence_deg=max_incidence_deg)
                if offsets is None:
                    im, v = synthesize(d, rgb, cam, target, method, True, max_fill_distance, fill_min_neighbours,
                                       lenses, visibility_radius, visibility_tol, **kw)
                    images[c0 - a:c1 - a] = im
                    valid[c0 - a:c1 - a] = v
                    continue
                for i in range(c1 - c0):  # a camera of its own per frame
                    im, v = synthesize(d[i:i + 1], rgb[i:i + 1], cam, target, method, True, max_fill_distance,
                                       fill_min_neighbours, offset_lenses(lenses, offsets[c0 + i - a]),
                                       visibility_radius, visibility_tol, **kw)
                    images[c0 + i - a] = im[0]
                    valid[c0 + i - a] = v[0]
    return images, valid


def _bench_stores(root: Path, depth: np.ndarray, rgb: np.ndarray, camera: dict, episodes: tuple[int, ...]):
    """An episode store and a (metric, float16) depth store of these frames, as ingest and the
    depth stage write them (one-frame chunks), for the bench: (episodes path, depth path)."""
    from exaug.pipeline.stores import (  # lazy: loads numcodecs, zarr
        DEPTH_SCHEMA,
        EPISODES_SCHEMA,
        StoreWriter,
    )

    n = len(depth)
    ends = np.cumsum(episodes).astype(np.int64)
    ep, dp = root / "episodes.zarr", root / "depth.zarr"
    w = StoreWriter(ep, EPISODES_SCHEMA, attrs={
        "dataset": "bench", "format": "bench", "rate": 4.0, "camera": camera, "pair_window": 12,
        "robot": {"name": "bench", "radius": 0.3, "v_max": 0.5, "w_max": 1.0},
        "working_size": [camera["width"], camera["height"]], "truth": None,
        "episodes": [{"source": f"e{i}", "split": "train", "truth_id": None, "first_source_frame": 0}
                     for i in range(len(episodes))]})
    w.appender("data/rgb", rgb.shape, np.uint8).append(rgb)
    for key, v in (("time", np.arange(n) / 4.0), ("pose", np.zeros((n, 3))), ("vel", np.zeros((n, 2))),
                   ("cmd", np.zeros((n, 2))), ("collision", np.zeros(n, bool)),
                   ("source_frame", np.arange(n, dtype=np.int64)), ("meta/episode_ends", ends)):
        w.write(key if "/" in key else f"data/{key}", v)
    w.close()
    w = StoreWriter(dp, DEPTH_SCHEMA, attrs={"estimator": "gt", "metric": True, "scale_source": "bench",
                                             "camera": camera, "episodes_fingerprint": "bench"})
    w.appender("data/depth", depth.shape, np.float16).append(depth.astype(np.float16))
    w.write("meta/episode_ends", ends)
    w.close()
    for path in (ep, dp):
        (path / "_stage.json").write_text(json.dumps({"fingerprint": "bench"}))
    return ep, dp


def bench(batch: int = 16, repeats: int = 3, threads: int | None = 1, episodes: tuple[int, ...] | None = None) -> dict:
    """Frames/s of the render stage's per-frame work from a 416x128 fisheye source into each
    paper target camera, on a synthetic box-room depth, and in the same run the splat kernel
    alone on that camera's own pixels and keys (``render_<cam>_kernel_fps``, measured as
    before) and their ratio (``render_<cam>_vs_kernel``: 1.0 = the stage costs no more than
    its kernel).

    ``render_<cam>_fps`` is what ``RenderStage.process`` does to a partition: open an episode
    and a float16 depth store of ``episodes`` (frames per episode; default: the stage's default
    partition, ``block_frames`` = 256 frames, across an episode boundary; written here, one-frame
    chunks as ingest and depth write them), :func:`render_range` (read the depth and the images,
    the target camera and its lenses, per episode the source camera, :func:`synthesize`) and
    write the part file.  ``render_<cam>_synth_fps`` is :func:`synthesize` alone on ``batch``
    in-memory frames (back-projection with flying-pixel mask, mount to mount, projection,
    paper splat with hole filling; the compiled kernel when available), ``_torch_fps`` the same
    in torch (``backend="torch"``: the path without a C compiler).  ``threads`` (default 1:
    what each process-pool worker gets on a 2-core machine; None = torch's current count) is
    the same for all.  Medians over ``repeats`` rounds; a round times one stage call and then,
    one call at a time, as many ``batch``-frame calls of synthesize and of the kernel as make up
    the stage's frames, and the ratio is taken round by round before its median, so that its two
    sides are sampled over the same few seconds (this machine's speed moves by 1.5x within a
    minute); torch apart, in at most 3 rounds (its float64 temporaries would evict the others'
    data).
    ``render_load_average``: the 1-minute load at the start (compare figures only on a quiet
    machine)."""
    import torch  # lazy: loads torch

    from exaug.pipeline import splat_kernel  # lazy: loads torch
    from exaug.pipeline.backproject import SKY_DEPTH, colored_cloud  # lazy: loads torch
    from exaug.pipeline.cameras import Camera  # lazy: loads torch
    from exaug.pipeline.splat import splat  # lazy: loads torch
    from exaug.pipeline.stores import DepthStore, EpisodeStore  # lazy: loads numcodecs, zarr

    if episodes is None:  # the render stage's default partition (one zarr shard), two episodes
        from exaug.pipeline.depth_inputs import BACKPROJECT_PARAMS  # lazy: loads numcodecs, zarr

        n = int(BACKPROJECT_PARAMS["block_frames"].default)
        episodes = (n // 2, n - n // 2)
    prev_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    src_manifest = validate_camera({"model": "kannala_brandt", "width": 416, "height": 128, "fx": 130.0,
                                    "fy": 40.0, "cx": 207.5, "cy": 63.5, "max_theta": 1.65, "name": "bench_source",
                                    "mount": {"xyz": [0.0, 0.0, 0.46], "rpy": [0.0, 0.0, 0.0]}})
    src = Camera.from_manifest(src_manifest)
    g = torch.Generator().manual_seed(0)
    vv, uu = torch.meshgrid(torch.arange(128.0), torch.arange(416.0), indexing="ij")
    depth = (2.0 + 2.0 * (uu > 250).float() + 0.4 * torch.sin(uu / 17) + 0.05 * torch.rand(batch, 128, 416, generator=g))
    rgb = torch.randint(0, 256, (batch, 128, 416, 3), generator=g, dtype=torch.uint8)

    def timed(*fns, calls=None, rounds=repeats):
        # each fn once to warm up, then ``rounds`` rounds of every fn in turn, fn i called calls[i]
        # times a round, so that fns measured together see the same load (a shared machine's speed
        # moves within seconds); per fn and round, the seconds of its calls summed
        calls = calls or [1] * len(fns)
        for fn in fns:
            fn()
        ts = np.zeros((rounds, len(fns)))
        for r in range(rounds):
            for j, (fn, k) in enumerate(zip(fns, calls)):
                for _ in range(k):
                    t0 = time.perf_counter()
                    fn()
                    ts[r, j] += time.perf_counter() - t0
        return ts

    out = {"render_threads": torch.get_num_threads(), "render_kernel_path": splat_kernel.available(),
           "render_load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")}
    n_stage = int(sum(episodes))
    reps = -(-n_stage // batch)  # the stage's frames: the bench batch, repeated
    with torch.no_grad(), tempfile.TemporaryDirectory(prefix="exaug-bench-render-") as tmp:
        tmp = Path(tmp)
        ep, dp = _bench_stores(tmp, depth.repeat(reps, 1, 1)[:n_stage].numpy(),
                               rgb.repeat(reps, 1, 1, 1)[:n_stage].numpy(), src_manifest, tuple(episodes))
        for name in PAPER_TARGET_CAMERAS:
            manifest = load_camera(shipped_manifest("cameras", name))
            cam = Camera.from_manifest(manifest)
            lenses = target_lenses(cam)
            stem = Path(name).stem

            def stage(manifest=manifest):
                es, ds = EpisodeStore(ep), DepthStore(dp)
                target = Camera.from_manifest(manifest)
                im, v = render_range(es, ds, 0, es.n_frames, 1.0, target, target_lenses(target), batch=batch)
                np.savez(tmp / "render.npz", image=im, valid=v)

            def once(cam=cam, lenses=lenses, backend="auto"):
                return synthesize(depth, rgb, src, cam, "paper", lenses=lenses, sky_depth=SKY_DEPTH, backend=backend)

            pts, col, ok = colored_cloud(depth, rgb, src, sky_depth=SKY_DEPTH)
            col = col.reshape(batch, -1, 3)
            per_lens = [(lens_keys(pts.reshape(batch, -1, 3), ok.reshape(batch, -1), lens), mask)
                        for lens, mask in lenses]

            def kernel(cam=cam, per_lens=per_lens, col=col):
                for (uv, key), mask in per_lens:
                    splat(uv, key, col, cam.height, cam.width, method="paper", mask=mask)

            # a round: one stage call (n_stage frames), and as many batch calls of the others
            ts = timed(stage, once, kernel, calls=[1, reps, reps])
            fps = np.array([n_stage, reps * batch, reps * batch]) / ts  # (rounds, 3) frames/s
            # apart: torch's float64 temporaries (hundreds of MB) would evict the others' data
            t_torch = timed(lambda once=once: once(backend="torch"), rounds=min(repeats, 3))
            out[f"render_{stem}_fps"] = float(np.median(fps[:, 0]))
            out[f"render_{stem}_synth_fps"] = float(np.median(fps[:, 1]))
            out[f"render_{stem}_torch_fps"] = float(np.median(batch / t_torch[:, 0]))
            out[f"render_{stem}_kernel_fps"] = float(np.median(fps[:, 2]))
            # the ratio round by round (its two sides a second apart), then the median
            out[f"render_{stem}_vs_kernel"] = float(np.median(fps[:, 0] / fps[:, 2]))
    torch.set_num_threads(prev_threads)
    return out
