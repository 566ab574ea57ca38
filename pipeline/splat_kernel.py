"""The render kernel (``splat_kernel.c``): building it, and calling it from torch tensors.

The C file is the canonical definition of every rendered byte (its header says why): a camera's
rays for every model (:func:`rays_cpu`), the back-projection (:func:`cloud_cpu`), the target's
projection for every model (:func:`lens_keys_cpu`), the splat (:func:`splat_cpu`) and the whole
per-frame synthesis of the render stage (:func:`synth_cpu`).  The torch code in ``splat.py``,
``viewsynth.py``, ``backproject.py`` and ``cameras.py`` computes the same maths on CUDA and
where no C compiler exists; there the splat gives the same bits from the same pixel coordinates,
and the floating-point geometry agrees within ``TORCH_UV_TOLERANCE_PX`` (tests/test_render.py).

The source is compiled with the system C compiler (``$CC``, else gcc or cc) on first use into
``$XDG_CACHE_HOME/exaug`` (default ``~/.cache/exaug``), one shared library per build variant
(:data:`VARIANTS`: portable, AVX2, AVX-512), keyed by a hash of the source, the compiler's path
and version, and every flag.  The best variant the CPU runs is loaded; all give the same bytes
(tests/test_render_bytes.py builds each one the CPU can run and checks it against golden sha256s).
``EXAUG_SPLAT_KERNEL=0`` turns the kernel off (torch everywhere).  When the build fails, one line
on stderr says why, and rendering falls back to torch (:func:`build_error`).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from exaug.pipeline.geometry import portable_sincos
from exaug.pipeline.render_defaults import COS_MAX_INCIDENCE, FLYING_RATIO, FLYING_REL_JUMP

SOURCE = Path(__file__).with_name("splat_kernel.c")
#: Every flag of every build.  -ffp-contract=off: no fused multiply-add anywhere (the definition's
#: arithmetic is the written one); no fast-math; -fno-math-errno and -fno-trapping-math change no
#: value (no FP exceptions or errno are read) and let branch-free loops vectorise.  No OpenMP: a
#: second OpenMP runtime beside torch's spins idle threads; frames go to Python threads instead.
BASE_FLAGS = ("-O3", "-fPIC", "-shared", "-std=gnu11", "-Wall", "-Wextra", "-ffp-contract=off", "-fno-math-errno",
              "-fno-trapping-math")
#: Build variants: extra flags, and the /proc/cpuinfo flags a CPU needs to run them.
VARIANTS = {
    "portable": ((), frozenset()),
    "avx2": (("-DEXAUG_SIMD=2",), frozenset({"avx2", "fma"})),
    "avx512": (("-DEXAUG_SIMD=3",), frozenset({"avx2", "fma", "avx512f", "avx512dq", "avx512vl", "avx512bw"})),
}
MAX_CHANNELS = 16
#: Floats per camera description (splat_kernel.c's DESC_DOUBLES) and Depth360 lines it holds.
DESC_DOUBLES = 96
MAX_LINES = 35
#: How far the torch path's target pixel coordinates may lie from the kernel's (px): float64
#: geometry from float32 points, transcendental functions from another library, another
#: rounding order (tests/test_render.py).
TORCH_UV_TOLERANCE_PX = 1e-5
_MODEL_IDS = {"pinhole": 0, "kannala_brandt": 1, "ucm": 2, "eucm": 2, "double_sphere": 3, "equirectangular": 4,
              "learned": 5}

_LOCK = threading.Lock()
_LIBS: dict[str, ctypes.CDLL] = {}
_ERRORS: dict[str, str] = {}
_WARNED = False


class KernelBuildError(RuntimeError):
    """The C compiler could not build the kernel (the message holds its output)."""


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "exaug"


def cpu_variants() -> list[str]:
    """The build variants this CPU runs, most capable last (x86-64 Linux: /proc/cpuinfo)."""
    out = ["portable"]
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return out
    try:
        m = re.search(r"^flags\s*:(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
    except OSError:
        return out
    have = set(m.group(1).split()) if m else set()
    return out + [v for v in ("avx2", "avx512") if VARIANTS[v][1] <= have]


def _compiler() -> str:
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise KernelBuildError("no C compiler found ($CC unset, no gcc or cc on PATH)")
    return cc


def build(variant: str) -> Path:
    """Compile ``variant`` (cached) and return the shared library's path; KernelBuildError with the
    compiler's output when it fails."""
    cc = _compiler()
    flags = [*BASE_FLAGS, *VARIANTS[variant][0]]
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise KernelBuildError(f"{cc} --version failed: {e}") from None
    src = SOURCE.read_bytes()
    h = hashlib.sha256(b"\0".join([src, cc.encode(), version.encode(), " ".join(flags).encode()])).hexdigest()[:16]
    d = _cache_dir()
    so = d / f"render-{variant}-{h}.so"
    if so.is_file():
        return so
    d.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=d) as tmp:
        out = Path(tmp) / "kernel.so"
        try:
            r = subprocess.run([cc, *flags, str(SOURCE), "-o", str(out), "-lm"], capture_output=True, text=True,
                               timeout=600)
        except (OSError, subprocess.SubprocessError) as e:
            raise KernelBuildError(f"{cc} could not run: {e}") from None
        if r.returncode != 0 or not out.is_file():
            msg = (r.stderr or r.stdout).strip() or f"exit code {r.returncode}"
            raise KernelBuildError(f"{cc} failed to compile {SOURCE.name} ({variant}):\n{msg}")
        os.replace(out, so)  # atomic: concurrent builders each publish a whole file
    return so


def _load(so: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(so))
    ptr, i32, f32 = ctypes.c_void_p, ctypes.c_int, ctypes.c_float
    sigs = {
        # uv depth colors, B N C H W, paper fill maxd minn visr, visf, img valid
        "exaug_splat": [ptr] * 3 + [i32] * 10 + [f32, ptr, ptr],
        # desc Rt owner, H W, cos_max, dirs origin ok rays lens_ok
        "exaug_rays": [ptr] * 3 + [i32] * 2 + [ctypes.c_double] + [ptr] * 5,
        # depth rgb dirs origin ray_ok, B H W flying, rj ratio, sky, sky_depth, pts col ok
        "exaug_cloud": [ptr] * 5 + [i32] * 4 + [f32, f32, i32, f32] + [ptr] * 3,
        "exaug_lens_keys": [ptr, ptr, i32, i32, ptr, ptr, ptr, ptr],
        # ... as exaug_cloud's first 13, then n_lens desc T masks h w paper fill maxd minn visr visf images valid
        "exaug_synth": [ptr] * 5 + [i32] * 4 + [f32, f32, i32, f32] + [i32, ptr, ptr, ptr] + [i32] * 7
                       + [f32, ptr, ptr],
        "exaug_elementary": [ptr, ptr, i32, ptr, ptr, ptr],
    }
    for name, args in sigs.items():
        f = getattr(lib, name)
        f.restype = None if name == "exaug_elementary" else i32
        f.argtypes = args
    return lib


def library(variant: str | None = None) -> ctypes.CDLL:
    """The loaded kernel: ``variant``, or the best one this CPU runs.  KernelBuildError when it
    cannot be built."""
    variant = variant or cpu_variants()[-1]
    with _LOCK:
        if variant in _LIBS:
            return _LIBS[variant]
        if variant in _ERRORS:
            raise KernelBuildError(_ERRORS[variant])
        try:
            _LIBS[variant] = _load(build(variant))
        except (KernelBuildError, OSError) as e:
            _ERRORS[variant] = str(e)
            raise KernelBuildError(str(e)) from None
        return _LIBS[variant]


def build_error() -> str | None:
    """Why the kernel is not in use (None: it is): disabled, or the build's error."""
    if os.environ.get("EXAUG_SPLAT_KERNEL", "1") == "0":
        return "disabled by EXAUG_SPLAT_KERNEL=0"
    try:
        library()
    except KernelBuildError as e:
        return str(e)
    return None


def available() -> bool:
    """True when the kernel is built (or builds now) and not disabled.  The first failure prints
    one line on stderr saying why; rendering then runs in torch."""
    global _WARNED
    why = build_error()
    if why is not None and not _WARNED and os.environ.get("EXAUG_SPLAT_KERNEL", "1") != "0":
        _WARNED = True
        print(f"exaug: the render kernel was not built ({why.splitlines()[0]}); rendering with torch, "
              "within tolerance of the kernel's bytes", file=sys.stderr)
    return why is None


def backend_name() -> str:
    """What renders on the CPU now: ``kernel-<variant>`` or ``torch`` (recorded in shards)."""
    return f"kernel-{cpu_variants()[-1]}" if available() else "torch"


def _lib(variant: str | None = None) -> ctypes.CDLL:
    if variant is None and not available():
        raise RuntimeError(f"the render kernel is not available: {build_error()}")
    return library(variant)


# ----------------------------------------------------------------------------------------------
# cameras as the kernel reads them


def describe(camera) -> tuple[np.ndarray, np.ndarray]:
    """A (non dual-fisheye) camera as the kernel reads it: its description (DESC_DOUBLES,) float64
    (the layout of splat_kernel.c's "Camera description", from ``Camera.model_constants()``) and
    (12,) float32, the first three rows of its optical-from-robot transform."""
    k = camera.model_constants()
    if k["model"] not in _MODEL_IDS:
        raise ValueError(f"the kernel describes single-lens cameras; split a {k['model']} camera into its lenses")
    c = np.zeros(DESC_DOUBLES, np.float64)
    c[0] = _MODEL_IDS[k["model"]]
    c[1:7] = (k["fx"], k["fy"], k["cx"], k["cy"], k["width"] - 0.5, k["height"] - 0.5)
    if k["model"] == "pinhole":
        c[7:10] = k["k"]
        c[11:14] = (k["p1"], k["p2"], float(k["distorted"]))
        c[14] = k["rho_lim"] ** 2
    elif k["model"] == "kannala_brandt":
        c[7:11] = k["k"]
        c[14:16] = (k["theta_lim"], k["rd_lim"])
    elif k["model"] in ("ucm", "eucm"):
        c[16:20] = (k["alpha"], k["beta"], 0.0, k["w"])
    elif k["model"] == "double_sphere":
        c[16:20] = (k["alpha"], 0.0, k["xi"], k["w"])
    elif k["model"] == "learned":
        a, b = k["lines"]
        if not 1 <= len(a) <= MAX_LINES:
            raise ValueError(f"the kernel takes 1 to {MAX_LINES} lens-profile lines, the camera has {len(a)}")
        c[20:24] = k["ellipse"]
        c[24] = len(a)
        c[25:25 + len(a)] = a
        c[25 + len(a):25 + 2 * len(a)] = b
    T = np.asarray(camera.optical_from_robot_rows(), np.float64).astype(np.float32).reshape(12)
    return c, T


_RAYS: dict = {}  # (variant, the lenses' descriptions, mounts and ownership) -> _rays_uncached's arrays
_RAYS_MAX = 16
_RAYS_LOCK = threading.Lock()


def incidence_cos(max_incidence_deg: float | None = None) -> float:
    """cos of the incidence limit of back-projection, the kernel's ``cos_max`` (and the torch
    path's, ``backproject._torch_rays``): :data:`~exaug.pipeline.render_defaults.COS_MAX_INCIDENCE`
    (None, the default ``MAX_INCIDENCE_DEG``), else of ``max_incidence_deg`` (params
    ``max_incidence_deg``), from the portable cosine: the same bits on every CPU, as the kernel's
    rays need."""
    if max_incidence_deg is None:
        return COS_MAX_INCIDENCE
    if not 0.0 < float(max_incidence_deg) < 90.0:
        raise ValueError(f"max_incidence_deg must lie in (0, 90): z-depth has no ray beyond, got {max_incidence_deg}")
    return portable_sincos(float(max_incidence_deg) * (np.pi / 180.0))[1]


def _rays(camera, variant: str | None = None, max_incidence_deg: float | None = None):
    """``_rays_uncached``, cached: the render stage calls the kernel once per batch of frames with
    the same source camera, and its rays cost a tenth of a 16-frame batch's synthesis.  The
    arrays are shared between callers: read them, never write them."""
    parts = [camera] if camera.model != "dual_fisheye" else [camera.lens("front"), camera.lens("rear")]
    cos_max = incidence_cos(max_incidence_deg)
    h = hashlib.sha256(repr((variant, camera.model, camera.height, camera.width, cos_max.hex())).encode())
    for lens in parts:
        c, T = describe(lens)
        h.update(c.tobytes())
        h.update(T.tobytes())
        h.update(np.asarray(lens.mount_rows(), np.float64).tobytes())
    if camera.model == "dual_fisheye":
        h.update(np.packbits(camera.front_pixels()).tobytes())
    key = h.digest()
    with _RAYS_LOCK:
        hit = _RAYS.get(key)
    if hit is None:
        hit = _rays_uncached(camera, variant, cos_max)
        with _RAYS_LOCK:
            _RAYS[key] = hit
            while len(_RAYS) > _RAYS_MAX:
                _RAYS.pop(next(iter(_RAYS)))
    return hit


def _rays_uncached(camera, variant: str | None, cos_max: float):
    lib = _lib(variant)
    H, W = camera.height, camera.width
    dirs = np.empty((H, W, 3), np.float32)
    origin = np.empty(3, np.float32)
    ok = np.empty((H, W), np.uint8)
    rays = np.empty((H, W, 3), np.float64)
    lens_ok = np.empty((H, W), np.uint8)
    parts = [(camera, None)]
    if camera.model == "dual_fisheye":
        front = camera.front_pixels()
        # each lens's own pixels back-project, each pixel's z-depth along its own lens's axis
        # (Camera.lens_sign); both lenses share the optical centre, so one origin serves both
        parts = [(camera.lens("front"), front), (camera.lens("rear"), ~front)]
    for i, (lens, own) in enumerate(parts):
        c, _ = describe(lens)
        Rt = np.ascontiguousarray(np.asarray(lens.mount_rows(), np.float64).reshape(12))
        d, o, k = np.empty_like(dirs), np.empty_like(origin), np.empty_like(ok)
        r, lk = np.empty_like(rays), np.empty_like(lens_ok)
        owner = None if own is None else np.ascontiguousarray(own, np.uint8)
        lib.exaug_rays(c.ctypes.data, Rt.ctypes.data, None if owner is None else owner.ctypes.data, H, W,
                       float(cos_max), d.ctypes.data, o.ctypes.data, k.ctypes.data, r.ctypes.data, lk.ctypes.data)
        if own is None:
            dirs, origin, ok, rays, lens_ok = d, o, k, r, lk
        elif i == 0:
            dirs, origin, ok = d, o, k
            rays[own], lens_ok[own] = r[own], lk[own]
        else:
            if not np.array_equal(o, origin):  # Camera.lens keeps the mount's translation exactly
                raise ValueError(f"{camera.name}: the lenses of a dual fisheye must share the optical centre")
            dirs[own], ok[own] = d[own], k[own]
            # the rear lens's unit rays in the dual camera's optical frame are turned by pi about y
            # (_RY180) and its roll; Camera.unproject gives them, the kernel needs only its validity
            lens_ok[own] = lk[own]
    return dirs, origin, ok.astype(bool), rays, lens_ok.astype(bool)


def rays_cpu(camera, variant: str | None = None, max_incidence_deg: float | None = None):
    """Kernel version of ``backproject.robot_rays`` for any camera: dirs (H, W, 3) float32 (robot
    frame, per unit z-depth along the pixel's own lens axis), origin (3,) float32 and ok (H, W)
    bool (a ray within ``max_incidence_deg``, default render_defaults.MAX_INCIDENCE_DEG, of its lens's
    axis; a dual fisheye: of either lens), and the camera's own validity (H, W) bool
    (``Camera.valid_mask``), numpy."""
    dirs, origin, ok, _rays_f64, lens_ok = _rays(camera, variant, max_incidence_deg)
    return dirs, origin, ok, lens_ok


def unit_rays_cpu(camera, variant: str | None = None):
    """Kernel version of ``Camera.ray_grid`` for a single-lens camera: unit rays (H, W, 3) float64
    in the optical frame and validity (H, W) bool."""
    if camera.model == "dual_fisheye":
        raise ValueError("unit_rays_cpu: single-lens cameras only")
    _, _, _, rays, lens_ok = _rays(camera, variant)
    return rays, lens_ok


# ----------------------------------------------------------------------------------------------
# calls on torch tensors


def _u8(t) -> torch.Tensor:
    return torch.as_tensor(t).detach().to(torch.uint8).contiguous()


def _f32(t) -> torch.Tensor:
    return torch.as_tensor(t).detach().to(torch.float32).contiguous()


_POOLS: dict = {}


def _pool(n: int) -> ThreadPoolExecutor:
    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(n, thread_name_prefix="exaug-render")
    return _POOLS[n]


def _split(B: int, run) -> None:
    """run(a, b) over frames [0, B) split across ``torch.get_num_threads()`` Python threads (the
    ctypes call releases the GIL); MemoryError when a call reports it ran out."""
    threads = max(1, min(B, torch.get_num_threads()))
    bounds = [(B * i // threads, B * (i + 1) // threads) for i in range(threads)]
    if threads == 1:
        errs = [run(0, B)]
    else:
        errs = list(_pool(threads).map(lambda ab: run(*ab) if ab[1] > ab[0] else 0, bounds))
    if any(errs):
        raise MemoryError("render kernel: out of memory")


def splat_cpu(uv, depth, colors, H: int, W: int, paper: bool, fill: bool, max_fill_distance: int,
              fill_min_neighbours: int, visibility_radius: int = 0, visibility_factor: float = 1.0,
              variant: str | None = None):
    """float32 CPU tensors uv (B,N,2), depth (B,N), colors (B,N,C) -> image (B,C,H,W) float32,
    valid (B,H,W) bool (``splat.splat``'s algorithm).  ``visibility_radius`` > 0 runs the paper
    variant's see-through test with ``visibility_factor`` = float32(1 + tol)."""
    lib = _lib(variant)
    B, N, C = colors.shape
    uv, depth, colors = _f32(uv), _f32(depth), _f32(colors)
    img = torch.empty(B, C, H, W, dtype=torch.float32)
    valid = torch.empty(B, H, W, dtype=torch.uint8)

    def run(a, b):
        return lib.exaug_splat(uv[a:b].data_ptr(), depth[a:b].data_ptr(), colors[a:b].data_ptr(), b - a, N, C, H, W,
                               int(paper), int(fill), int(max_fill_distance), int(fill_min_neighbours),
                               int(visibility_radius) if paper else 0, float(visibility_factor),
                               img[a:b].data_ptr(), valid[a:b].data_ptr())

    _split(B, run)
    return img, valid.to(torch.bool)


def _cloud_args(depth, rgb, dirs, origin, ray_ok, flying, rel_jump, ratio, sky_depth):
    B, H, W = depth.shape
    return [depth.data_ptr(), rgb.data_ptr(), dirs.data_ptr(), origin.data_ptr(), ray_ok.data_ptr(), B, H, W,
            int(bool(flying)), float(rel_jump), float(ratio), int(sky_depth is not None),
            float(sky_depth) if sky_depth is not None else 0.0]


def cloud_cpu(depth, rgb, dirs, origin, ray_ok, *, flying: bool = True, rel_jump: float = FLYING_REL_JUMP, ratio: float = FLYING_RATIO,
              sky_depth: float | None = None, variant: str | None = None):
    """``backproject.colored_cloud`` on the kernel: depth (B, H, W) float32 [m], rgb (B, H, W, 3)
    uint8, the source's rays (:func:`rays_cpu`: dirs (H, W, 3), origin (3,), ok (H, W)) -> points
    (B, H*W, 3) float32 robot frame (NaN where invalid), colours (B, H*W, 3) float32, valid
    (B, H*W) bool."""
    lib = _lib(variant)
    depth, rgb, dirs, origin, ray_ok = _f32(depth), _u8(rgb), _f32(dirs), _f32(origin), _u8(ray_ok)
    B, H, W = depth.shape
    pts = torch.empty(B, H * W, 3)
    col = torch.empty(B, H * W, 3)
    ok = torch.empty(B, H * W, dtype=torch.uint8)
    args = _cloud_args(depth, rgb, dirs, origin, ray_ok, flying, rel_jump, ratio, sky_depth)
    if lib.exaug_cloud(*args, pts.data_ptr(), col.data_ptr(), ok.data_ptr()):
        raise MemoryError("render kernel: out of memory")
    return pts, col, ok.to(torch.bool)


def lens_keys_cpu(points, ok, lens, variant: str | None = None):
    """``viewsynth.lens_keys`` on the kernel: points (B, N, 3) float32 robot frame, ok (B, N) ->
    uv (B, N, 2) float32 target pixels (NaN where the point is invalid) and key (B, N) float32,
    the range from the lens's optical centre [m] (NaN where the lens does not see the point)."""
    lib = _lib(variant)
    points, ok = _f32(points), _u8(ok)
    B, N, _ = points.shape
    c, T = describe(lens)
    uv = torch.empty(B, N, 2)
    key = torch.empty(B, N)
    if lib.exaug_lens_keys(points.data_ptr(), ok.data_ptr(), B, N, c.ctypes.data, T.ctypes.data, uv.data_ptr(),
                           key.data_ptr()):
        raise MemoryError("render kernel: out of memory")
    return uv, key


def synth_cpu(depth, rgb, source, lenses, height: int, width: int, paper: bool, fill: bool, max_fill_distance: int,
              fill_min_neighbours: int, visibility_radius: int = 0, visibility_factor: float = 1.0, *,
              flying: bool = True, rel_jump: float = FLYING_REL_JUMP, ratio: float = FLYING_RATIO, sky_depth: float | None = None,
              max_incidence_deg: float | None = None, variant: str | None = None):
    """The render stage's whole synthesis, one frame at a time while it is in cache: the source
    camera's rays (:func:`rays_cpu`, with ``max_incidence_deg``), the back-projection, then per
    target lens its projection, the splat and its mask, the lenses summed, rounded and clamped.
    depth (B, H, W) float32 [m], rgb (B, H, W, 3) uint8; ``lenses`` [(single-lens ``Camera``,
    (height, width) bool mask)] (``viewsynth.target_lenses``).  Returns images (B, height, width,
    3) uint8 and valid (B, height, width) bool, numpy."""
    lib = _lib(variant)
    depth, rgb = _f32(depth), _u8(rgb)
    B, H, W = depth.shape
    if H * W * 3 >= 1 << 31:
        raise ValueError(f"render kernel: {H}x{W} source pixels per frame is too many")
    dirs, origin, ray_ok, _ = rays_cpu(source, variant, max_incidence_deg)
    dirs, origin, ray_ok = _f32(dirs), _f32(origin), _u8(ray_ok)
    h, w = int(height), int(width)
    packed = [describe(lens) for lens, _ in lenses]
    desc = np.ascontiguousarray(np.stack([c for c, _ in packed]))
    T = np.ascontiguousarray(np.stack([t for _, t in packed]))
    masks = np.ascontiguousarray(np.stack([np.broadcast_to(np.asarray(m, bool), (h, w)) for _, m in lenses]), np.uint8)
    images = np.empty((B, h, w, 3), np.uint8)
    valid = np.empty((B, h, w), np.bool_)

    def run(a, b):
        args = _cloud_args(depth[a:b], rgb[a:b], dirs, origin, ray_ok, flying, rel_jump, ratio, sky_depth)
        return lib.exaug_synth(*args, len(lenses), desc.ctypes.data, T.ctypes.data, masks.ctypes.data, h, w,
                               int(paper), int(fill), int(max_fill_distance), int(fill_min_neighbours),
                               int(visibility_radius) if paper else 0, float(visibility_factor),
                               images[a:b].ctypes.data, valid[a:b].ctypes.data)

    _split(B, run)
    return images, valid


def elementary(x, y, variant: str | None = None):
    """The kernel's own sin, cos and atan2(y, x) of float64 arrays (for the tests)."""
    lib = _lib(variant)
    x = np.ascontiguousarray(x, np.float64)
    y = np.ascontiguousarray(y, np.float64)
    s, c, a = np.empty_like(x), np.empty_like(x), np.empty_like(x)
    lib.exaug_elementary(x.ctypes.data, y.ctypes.data, x.size, s.ctypes.data, c.ctypes.data, a.ctypes.data)
    return s, c, a


__all__ = ["available", "build", "build_error", "backend_name", "cpu_variants", "describe", "rays_cpu",
           "unit_rays_cpu", "splat_cpu", "cloud_cpu", "lens_keys_cpu", "synth_cpu", "elementary", "VARIANTS",
           "KernelBuildError", "MAX_CHANNELS", "TORCH_UV_TOLERANCE_PX"]
