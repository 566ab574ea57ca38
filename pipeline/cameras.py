"""Camera models: projection, unprojection, crop/resize/rotate, back-projection.

One class, :class:`Camera`, covers every model of a camera manifest (see
``manifests.CAMERA_MODEL_PARAMS``): ``pinhole`` (OpenCV plumb_bob), ``kannala_brandt``
(OpenCV fisheye, valid beyond 180 deg), ``ucm``, ``eucm``, ``double_sphere``,
``equirectangular``, ``dual_fisheye`` (Ricoh Theta S: two Kannala-Brandt lenses back to
back, both in one image) and ``learned`` (Depth360's piecewise-linear lens profile).
Equations: ``shared/reference/cameras.md``.

Conventions
-----------
- Points are in the camera's *optical* frame (x right, y down, z forward), metres.
- Pixels ``uv[..., 0] = u`` along the width, ``uv[..., 1] = v`` along the height; pixel
  centres at integers, so the image covers ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
- ``Camera.mount`` is the 4x4 robot-from-optical transform (float64).  The manifest's
  ``mount`` is the pose of the camera *body* frame (x forward, y left, z up) in the robot
  frame; ``mount = T(xyz, rpy) @ BODY_FROM_OPTICAL``.
- All computation is float64 on the input's device; outputs come back in the input's
  floating dtype (float32 in, float32 out).  Every method is batched over leading dims.
- A camera is immutable: ``crop``, ``resize``, ``rotate90`` and ``lens`` return new ones.
  These are the only places intrinsics are rescaled.

Validity
--------
``project(xyz)`` says ``valid`` where the model maps the point to a pixel that sees the
scene: inside the model's field of view (e.g. z > 0 for a pinhole, incidence within the
lens's max_theta, inside the monotone range of a distortion polynomial), inside the lens
circle / ellipse, and (``in_image=True``, the default) inside the image.  ``unproject(uv)``
says ``valid`` where the pixel has a ray: the same lens conditions, Newton converged; it
does not check image bounds.  ``valid_mask()`` is ``unproject`` of every pixel.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from exaug.pipeline import geometry as geo
from exaug.pipeline.manifests import load_camera, shipped_manifest, validate_camera
from exaug.pipeline.planar import wrap_angle

__all__ = ["Camera", "backproject", "lens_lines", "learned_profile", "learned_height", "MODELS"]

MODELS = (
    "pinhole", "kannala_brandt", "ucm", "eucm", "double_sphere", "equirectangular", "dual_fisheye", "learned",
)

_F64 = torch.float64
#: Newton iterations (fixed upper bound; the loop stops early once every point converged).
_NEWTON_ITERS = 30
#: |residual| accepted as converged, in normalised image units (1e-9 ~ 1e-7 px at f = 100 px).
_NEWTON_TOL = 1e-9

# One clockwise image quarter-turn: the new optical frame is the old one rotated by +90 deg
# about z, so p_new = RZ90 @ p_old (i.e. (x, y, z) -> (-y, x, z)).
_RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# The rear lens of a dual fisheye: the front one turned by pi about the vertical (optical y).
_RY180 = np.diag([-1.0, 1.0, -1.0])


def _rz(angle: float) -> np.ndarray:
    s, c = geo.portable_sincos(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b of 4x4 float64 transforms, each entry summed in a fixed order.  A camera's constants
    (its mount) then do not depend on which BLAS kernel numpy's matmul picks on this CPU."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.array([[((a[i, 0] * b[0, j] + a[i, 1] * b[1, j]) + a[i, 2] * b[2, j]) + a[i, 3] * b[3, j]
                      for j in range(4)] for i in range(4)], np.float64)


def _transform(R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    return T


def _invert(m: np.ndarray) -> np.ndarray:
    """The inverse of a rigid 4x4 transform, (R^T, -R^T t), summed in a fixed order."""
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    for i in range(3):
        out[i, 3] = -((m[0, i] * m[0, 3] + m[1, i] * m[1, 3]) + m[2, i] * m[2, 3])
    return out


def _wrap(a: float) -> float:
    """A camera constant wrapped to [-pi, pi), a rounding residue of pi - pi snapped to 0."""
    a = float(wrap_angle(a))
    return 0.0 if abs(a) < 1e-15 else a


def _to64(x, device=None) -> tuple[torch.Tensor, torch.dtype]:
    """Input (tensor, ndarray or list) as float64 tensor plus the dtype to return."""
    if isinstance(x, torch.Tensor):
        out_dtype = x.dtype if x.is_floating_point() else torch.float32
        return x.to(dtype=_F64, device=device if device is not None else x.device), out_dtype
    arr = np.asarray(x)
    out_dtype = torch.float32 if arr.dtype == np.float32 else _F64
    return torch.as_tensor(arr, dtype=_F64, device=device), out_dtype


def _safe_div(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return a / torch.where(b == 0, torch.ones_like(b), b)


def _poly_odd(theta: torch.Tensor, k: tuple[float, ...]) -> torch.Tensor:
    """theta * (1 + k1 theta^2 + k2 theta^4 + ...), Horner."""
    t2 = theta * theta
    acc = torch.zeros_like(theta)
    for kk in reversed(k):
        acc = (acc + kk) * t2
    return theta * (1.0 + acc)


def _poly_odd_deriv(theta: torch.Tensor, k: tuple[float, ...]) -> torch.Tensor:
    """d/dtheta of :func:`_poly_odd`: 1 + 3 k1 theta^2 + 5 k2 theta^4 + ..."""
    t2 = theta * theta
    acc = torch.zeros_like(theta)
    for i in reversed(range(len(k))):
        acc = (acc + (2 * i + 3) * k[i]) * t2
    return 1.0 + acc


def _monotone_limit(k: tuple[float, ...], upper: float) -> float:
    """Largest t in [0, upper] with d/dt [t (1 + k1 t^2 + ...)] > 0 on [0, t]."""
    if not any(k):
        return upper
    t = np.linspace(0.0, upper, 200001)
    t2 = t * t
    d = np.ones_like(t)
    power = np.ones_like(t)
    for i, kk in enumerate(k):
        power = power * t2  # products, not np.power (libm / SVML by CPU): the same bits everywhere
        d += (2 * i + 3) * kk * power
    bad = np.nonzero(d <= 0)[0]
    return float(upper if len(bad) == 0 else t[max(bad[0] - 1, 0)])


# ----------------------------------------------------------------------------
# Depth360 learned lens profile (torch, differentiable)


def lens_lines(drops: torch.Tensor, widths: torch.Tensor, eps: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-bin lines of Depth360's lens profile h(r) through its knots, on the normalised radius r in [0, 1].

    Args:
        drops: (..., B) height drops dh_k of the bins (summing to 1): knot heights 1 -> 0.
        widths: (..., B) bin widths w_k (summing to 1): knot radii 0 -> 1.
        eps: added to each bin's width and to b's numerator (the depth network's guard; 0 here).
    Returns:
        (a, b): (..., B) each, the line of bin k through (r_k, h_k) and (r_k+1, h_k+1), so that
        h(r) = clamp(min_k (a_k r + b_k), 0, 1) (:func:`learned_height`) where h is concave.
        Differentiable in both inputs.
    """
    zero = torch.zeros_like(drops[..., :1])
    h = 1.0 - torch.cat([zero, torch.cumsum(drops, -1)], -1)  # (..., B+1) knot heights
    r = torch.cat([zero, torch.cumsum(widths, -1)], -1)  # (..., B+1) knot radii
    dr = r[..., 1:] - r[..., :-1] + eps
    a = (h[..., 1:] - h[..., :-1]) / dr
    b = (h[..., :-1] * r[..., 1:] - h[..., 1:] * r[..., :-1] + eps) / dr
    return a, b


def learned_profile(slopes: torch.Tensor, widths: torch.Tensor, eps: float = 1e-12):
    """:func:`lens_lines` of a profile given by its slope weights instead of its drops.

    Args:
        slopes: (..., B) non-negative slope weights alpha_k (bin k's slope is -sum_{i<=k} alpha_i,
            up to the scale that makes h(1) = 0: concave by construction).
        widths: (..., B) positive bin widths w_k summing to 1.
    Returns:
        (a, b): (..., B) each, as :func:`lens_lines` (h(0) = 1, h(1) = 0).
    """
    c = torch.cumsum(slopes, dim=-1)  # c_k = sum_{i<=k} alpha_i
    total = (c * widths).sum(dim=-1, keepdim=True).clamp_min(eps)
    return lens_lines(c * widths / total, widths)


def _lines_fixed_order(slopes, widths) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """:func:`learned_profile`'s lines (a, b) in float64, every sum taken left to right in Python
    (torch's reductions change their order with the CPU's vector width)."""
    c, acc = [], 0.0
    for x in slopes:
        acc += float(x)
        c.append(acc)
    total = 0.0
    for ck, wk in zip(c, widths):
        total += ck * float(wk)
    total = max(total, 1e-12)
    a, b, dh_sum, r_sum = [], [], 0.0, 0.0
    for ck, wk in zip(c, widths):
        wk = float(wk)
        ak, dh = -ck / total, ck * wk / total
        hk = 1.0 - dh_sum  # h at the bin's left knot r_sum
        a.append(ak)
        b.append(hk - ak * r_sum)
        dh_sum += dh
        r_sum += wk
    return tuple(a), tuple(b)


def learned_height(r: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """h(r) for radii r (...), lines a, b (B,) or broadcastable (..., B)."""
    return (a * r[..., None] + b).amin(dim=-1).clamp(0.0, 1.0)


# ----------------------------------------------------------------------------


class Camera:
    """A calibrated camera (any model of ``manifests.CAMERA_MODEL_PARAMS``) with its mount.

    Build with :meth:`from_manifest` (the dict of ``manifests.validate_camera`` /
    ``load_camera``), or with the transforms of an existing camera.  Internally every model
    keeps pixel intrinsics ``fx fy cx cy`` (the equirectangular and learned cameras' own
    parameterisations are converted), so crop/resize/rotate90 are one code path.

    ``params`` (read-only) holds, besides ``fx fy cx cy`` (px): pinhole ``k1 k2 p1 p2 k3``;
    kannala_brandt / dual_fisheye ``k1..k4``, ``max_theta`` (rad or None), ``rd_max`` (lens
    circle radius / fx, or None); dual_fisheye also ``cx_rear cy_rear`` (px) and
    ``roll_front roll_rear`` (the manifest's lens_roll / lens_roll_rear); ucm ``alpha``; eucm
    ``alpha beta``; double_sphere ``xi alpha``; learned ``slopes widths ellipse``.
    A dual_fisheye pixel belongs to the lens whose centre is nearer.
    """

    def __init__(self, model: str, width: int, height: int, params: dict[str, Any],
                 mount=None, name: str | None = None, description: str | None = None):
        if model not in MODELS:
            raise ValueError(f"unknown camera model {model!r}; expected one of {', '.join(MODELS)}")
        if int(width) <= 0 or int(height) <= 0:
            raise ValueError(f"camera size must be positive, got {width}x{height}")
        self.model = model
        self.width = int(width)
        self.height = int(height)
        self.params = dict(params)
        m = np.eye(4) if mount is None else np.asarray(
            mount.detach().cpu().numpy() if isinstance(mount, torch.Tensor) else mount, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"mount must be a 4x4 transform, got shape {m.shape}")
        self._mount = m
        self.name = name or model
        self.description = description
        self._cache: dict[Any, Any] = {}
        self._derive()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_manifest(cls, d: dict) -> "Camera":
        """From a camera mapping (validated here again, so raw mappings work too)."""
        d = validate_camera(d)
        model = d["model"]
        W, H = d["width"], d["height"]
        p: dict[str, Any] = {}
        if model == "equirectangular":
            p.update(fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"])
        elif model == "learned":
            if W < 2 or H < 2:
                raise ValueError("a learned camera needs an image of at least 2x2 pixels")
            c_x, c_y = (W - 1) / 2.0, (H - 1) / 2.0
            # x = ox + sx (u - c_x) / c_x  ==  (u - cx) / fx  with fx = c_x / sx, cx = c_x - ox fx
            fx, fy = c_x / d["sx"], c_y / d["sy"]
            p.update(fx=fx, fy=fy, cx=c_x - d["ox"] * fx, cy=c_y - d["oy"] * fy,
                     slopes=list(d["slopes"]), widths=list(d["widths"]),
                     ellipse=list(d["ellipse"]) if d.get("ellipse") is not None
                     else [d["ox"], d["oy"], d["sx"], d["sy"]])
        else:
            p.update(fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"])
        if model == "pinhole":
            p.update({k: d[k] for k in ("k1", "k2", "p1", "p2", "k3")})
        elif model in ("kannala_brandt", "dual_fisheye"):
            p.update({k: d[k] for k in ("k1", "k2", "k3", "k4")})
            p["max_theta"] = d.get("max_theta")
            # The lens circle is kept in normalised units (radius / fx) so that it follows
            # resizes exactly (it becomes an ellipse under anisotropic scaling).
            p["rd_max"] = None if d.get("lens_radius") is None else d["lens_radius"] / d["fx"]
            if model == "dual_fisheye":
                p["cx_rear"], p["cy_rear"] = d["cx_rear"], d["cy_rear"]
                p["roll_front"] = d["lens_roll"]
                p["roll_rear"] = d["lens_roll_rear"] if d.get("lens_roll_rear") is not None else -d["lens_roll"]
        elif model == "ucm":
            p["alpha"] = d["alpha"]
        elif model == "eucm":
            p.update(alpha=d["alpha"], beta=d["beta"])
        elif model == "double_sphere":
            p.update(xi=d["xi"], alpha=d["alpha"])
        mount = d["mount"]
        robot_from_body = geo.make_transform(geo.portable_rpy_to_matrix(mount["rpy"]),
                                             np.asarray(mount["xyz"], dtype=np.float64))
        robot_from_optical = _compose(robot_from_body, _transform(geo.BODY_FROM_OPTICAL))
        return cls(model, W, H, p, robot_from_optical, d.get("name"), d.get("description"))

    @classmethod
    def from_learned(cls, slopes, widths, sx: float, sy: float, ox: float, oy: float, width: int, height: int,
                     mount=None, name: str = "learned", description: str | None = None, drops=None) -> "Camera":
        """A learned camera from one image's Depth360 head outputs (floats or 0-d/1-d tensors).

        ``slopes`` are the non-negative slope weights alpha_k; pass ``slopes=None`` and
        ``drops`` (the height drops dh_k, summing to 1) to build it from the drops instead
        (c_k = dh_k / w_k must not decrease: h must be concave).
        """
        def f(t) -> Any:  # a tensor as floats (a list, or one float), anything else as it is
            return t.detach().cpu().double().tolist() if isinstance(t, torch.Tensor) else t

        widths = list(f(widths))
        if slopes is None:
            if drops is None:
                raise ValueError("from_learned needs slopes or drops")
            c = np.asarray(f(drops), dtype=np.float64) / np.asarray(widths, dtype=np.float64)
            if np.any(np.diff(c) < -1e-9 * max(1.0, float(np.abs(c).max()))):
                raise ValueError("drops / widths must not decrease (a concave lens profile)")
            slopes = np.maximum(np.diff(c, prepend=0.0), 0.0).tolist()
        slopes = list(f(slopes))
        s = float(sum(widths))
        d = {"model": "learned", "name": name, "width": width, "height": height,
             "slopes": [float(x) for x in slopes], "widths": [float(w) / s for w in widths],
             "sx": float(f(sx)), "sy": float(f(sy)), "ox": float(f(ox)), "oy": float(f(oy))}
        cam = cls.from_manifest(d)
        if mount is not None:
            cam = cam._replace(mount=mount)
        cam.description = description
        return cam

    def to_manifest(self) -> dict:
        """The camera as a manifest mapping (``Camera.from_manifest(cam.to_manifest())`` == cam)."""
        p = self.params
        d: dict[str, Any] = {"model": self.model, "name": self.name, "width": self.width, "height": self.height}
        if self.model == "learned":
            c_x, c_y = (self.width - 1) / 2.0, (self.height - 1) / 2.0
            sx, sy = c_x / p["fx"], c_y / p["fy"]
            ox, oy = (c_x - p["cx"]) / p["fx"], (c_y - p["cy"]) / p["fy"]
            d.update(slopes=list(p["slopes"]), widths=list(p["widths"]), sx=sx, sy=sy, ox=ox, oy=oy)
            if not np.allclose(p["ellipse"], [ox, oy, sx, sy], rtol=0, atol=1e-12):
                d["ellipse"] = [float(e) for e in p["ellipse"]]
        else:
            d.update(fx=p["fx"], fy=p["fy"], cx=p["cx"], cy=p["cy"])
        if self.model == "pinhole":
            d.update({k: p[k] for k in ("k1", "k2", "p1", "p2", "k3")})
        elif self.model in ("kannala_brandt", "dual_fisheye"):
            d.update({k: p[k] for k in ("k1", "k2", "k3", "k4")})
            d["max_theta"] = p["max_theta"]
            d["lens_radius"] = None if p["rd_max"] is None else p["rd_max"] * p["fx"]
            if self.model == "dual_fisheye":
                d.update(cx_rear=p["cx_rear"], cy_rear=p["cy_rear"], lens_roll=p["roll_front"],
                         lens_roll_rear=p["roll_rear"])
            elif d["max_theta"] is None:
                del d["max_theta"]
            if d["lens_radius"] is None:
                del d["lens_radius"]
        elif self.model == "ucm":
            d["alpha"] = p["alpha"]
        elif self.model == "eucm":
            d.update(alpha=p["alpha"], beta=p["beta"])
        elif self.model == "double_sphere":
            d.update(xi=p["xi"], alpha=p["alpha"])
        robot_from_body = self._mount @ geo.make_transform(geo.OPTICAL_FROM_BODY, np.zeros(3))
        rpy = geo.matrix_to_rpy(robot_from_body[:3, :3])
        clean = lambda x: [0.0 if abs(float(v)) < 1e-14 else float(v) for v in x]  # noqa: E731
        d["mount"] = {"xyz": clean(robot_from_body[:3, 3]), "rpy": clean(rpy)}
        if self.description:
            d["description"] = self.description
        return {k: (float(v) if isinstance(v, (np.floating,)) else v) for k, v in d.items()}

    def _replace(self, width=None, height=None, mount=None, **params) -> "Camera":
        p = dict(self.params)
        p.update(params)
        return Camera(self.model, self.width if width is None else width, self.height if height is None else height,
                      p, self._mount if mount is None else mount, self.name, self.description)

    def _derive(self):
        """Precompute model limits (monotone ranges, lens circle, Depth360 lines)."""
        p = self.params
        if self.model in ("kannala_brandt", "dual_fisheye"):
            k = tuple(float(p[n]) for n in ("k1", "k2", "k3", "k4"))
            self._k = k
            lim = _monotone_limit(k, math.pi)
            if p.get("max_theta") is not None:
                lim = min(lim, float(p["max_theta"]))
            self._theta_lim = lim
            t = torch.tensor([lim], dtype=_F64)
            rd_lim = float(_poly_odd(t, k)[0])
            if p.get("rd_max") is not None:
                rd_lim = min(rd_lim, float(p["rd_max"]))
            self._rd_lim = rd_lim
        elif self.model == "pinhole":
            k = (float(p["k1"]), float(p["k2"]), float(p["k3"]))
            self._k = k
            # Radial monotone range in rho = tan(incidence); rho up to tan(89.9 deg).
            sn, cs = geo.portable_sincos(math.radians(89.9))
            self._rho_lim = _monotone_limit(k, sn / cs)
            self._distorted = any(k) or p["p1"] != 0 or p["p2"] != 0
        elif self.model == "learned":
            a, b = learned_profile(torch.tensor(p["slopes"], dtype=_F64), torch.tensor(p["widths"], dtype=_F64))
            self._lines = (a, b)
        elif self.model in ("ucm", "eucm", "double_sphere"):
            alpha = float(p["alpha"])
            self._w1 = alpha / (1 - alpha) if alpha <= 0.5 else (1 - alpha) / alpha
            if self.model == "double_sphere":
                xi = float(p["xi"])
                self._w2 = (self._w1 + xi) / math.sqrt(2 * self._w1 * xi + xi * xi + 1)

    # ------------------------------------------------------------------ properties

    @property
    def mount(self) -> torch.Tensor:
        """(4, 4) float64 robot-from-optical transform."""
        return torch.as_tensor(self._mount.copy(), dtype=_F64)

    @property
    def optical_from_robot(self) -> torch.Tensor:
        return torch.as_tensor(_invert(self._mount), dtype=_F64)

    def mount_rows(self) -> np.ndarray:
        """(3, 4) float64: the robot-from-optical transform's first three rows (R | t)."""
        return self._mount[:3].copy()

    def optical_from_robot_rows(self) -> np.ndarray:
        """(3, 4) float64: the optical-from-robot transform's first three rows."""
        return _invert(self._mount)[:3]

    def model_constants(self) -> dict:
        """Everything the projection and unprojection of a single-lens camera use (the public
        description the render kernel reads, ``splat_kernel.describe``): model, width, height,
        fx fy cx cy, and per model: pinhole ``k`` (k1, k2, k3), ``p1``, ``p2``, ``distorted``,
        ``rho_lim`` (monotone radial range, in tan(incidence)); kannala_brandt ``k`` (k1..k4),
        ``theta_lim`` [rad], ``rd_lim`` (normalised); ucm / eucm ``alpha``, ``beta`` (1 for UCM),
        ``w`` (the FoV bound w1); double_sphere ``alpha``, ``xi``, ``w`` (w2); learned
        ``ellipse`` and ``lines`` (a, b), Depth360's lines summed in a fixed order."""
        p = self.params
        out = {"model": self.model, "width": self.width, "height": self.height,
               "fx": float(p["fx"]), "fy": float(p["fy"]), "cx": float(p["cx"]), "cy": float(p["cy"])}
        if self.model == "pinhole":
            out.update(k=self._k, p1=float(p["p1"]), p2=float(p["p2"]), distorted=bool(self._distorted),
                       rho_lim=self._rho_lim)
        elif self.model in ("kannala_brandt", "dual_fisheye"):
            out.update(k=self._k, theta_lim=self._theta_lim, rd_lim=self._rd_lim)
        elif self.model in ("ucm", "eucm"):
            out.update(alpha=float(p["alpha"]), beta=1.0 if self.model == "ucm" else float(p["beta"]), w=self._w1)
        elif self.model == "double_sphere":
            out.update(alpha=float(p["alpha"]), xi=float(p["xi"]), w=self._w2)
        elif self.model == "learned":
            out.update(ellipse=tuple(float(e) for e in p["ellipse"]), lines=_lines_fixed_order(p["slopes"], p["widths"]))
        return out

    @property
    def fx(self) -> float:
        return float(self.params["fx"])

    @property
    def fy(self) -> float:
        return float(self.params["fy"])

    @property
    def cx(self) -> float:
        return float(self.params["cx"])

    @property
    def cy(self) -> float:
        return float(self.params["cy"])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return self.width, self.height

    def __repr__(self) -> str:
        return (f"Camera({self.name!r}, {self.model}, {self.width}x{self.height}, fx={self.fx:.4g}, "
                f"fy={self.fy:.4g}, cx={self.cx:.4g}, cy={self.cy:.4g})")

    # ------------------------------------------------------------------ image transforms

    def crop(self, x0: int, y0: int, w: int, h: int) -> "Camera":
        """The camera of the sub-image ``image[y0:y0+h, x0:x0+w]`` (may extend past the image)."""
        if w <= 0 or h <= 0:
            raise ValueError(f"crop size must be positive, got {w}x{h}")
        p = self.params
        upd = dict(cx=p["cx"] - x0, cy=p["cy"] - y0)
        if self.model == "dual_fisheye":
            upd.update(cx_rear=p["cx_rear"] - x0, cy_rear=p["cy_rear"] - y0)
        return self._replace(width=int(w), height=int(h), **upd)

    def resize(self, w: int, h: int) -> "Camera":
        """The camera of the image resized to ``w x h`` (anisotropic allowed).

        Pixel centres map as u' = (u + 0.5) w / W - 0.5 (cv2.resize / align_corners=False).
        """
        if w <= 0 or h <= 0:
            raise ValueError(f"resize size must be positive, got {w}x{h}")
        sx, sy = w / self.width, h / self.height
        p = self.params
        upd = dict(fx=p["fx"] * sx, fy=p["fy"] * sy, cx=(p["cx"] + 0.5) * sx - 0.5, cy=(p["cy"] + 0.5) * sy - 0.5)
        if self.model == "dual_fisheye":
            upd.update(cx_rear=(p["cx_rear"] + 0.5) * sx - 0.5, cy_rear=(p["cy_rear"] + 0.5) * sy - 0.5)
        return self._replace(width=int(w), height=int(h), **upd)

    def rotate90(self, k: int = 1) -> "Camera":
        """The camera of the image rotated ``k`` quarter turns *clockwise* (``np.rot90(img, -k)``).

        One clockwise turn maps pixel (u, v) -> (H - 1 - v, u).  The optical frame turns with
        the image about its z axis (p_new = Rz(+90 deg) p_old), so fx/fy, cx/cy (and the
        tangential coefficients p1/p2) permute and the mount becomes ``mount @ Rz(-90 deg)``:
        a point in the robot frame lands on the rotated pixel.  Equirectangular cameras only
        allow half turns.  A ``dual_fisheye`` camera keeps its mount (the camera body does not
        turn) and instead both ``lens_roll`` values drop by 90 degrees per clockwise turn.
        """
        k = int(k) % 4
        cam = self
        if self.model == "equirectangular" and k % 2:
            raise ValueError("an equirectangular camera can only be rotated by 180 degrees (k even)")
        if self.model == "equirectangular" and k == 2:
            p = self.params
            R = _rz(math.pi)
            return self._replace(cx=self.width - 1 - p["cx"], cy=self.height - 1 - p["cy"],
                                 mount=_compose(self._mount, _transform(R.T)))
        for _ in range(k):
            cam = cam._rotate_cw()
        return cam

    def _rotate_cw(self) -> "Camera":
        p = self.params
        W, H = self.width, self.height
        upd = dict(fx=p["fy"], fy=p["fx"], cx=H - 1 - p["cy"], cy=p["cx"])
        if self.model == "pinhole":
            # The tangential vector (p2, p1) turns with the image plane.
            upd.update(p1=p["p2"], p2=-p["p1"])
        elif self.model == "dual_fisheye":
            # The camera body (and mount) stays; each lens image turns, so both lens rolls
            # (the clockwise turn still needed to make a lens upright) drop by 90 degrees.
            upd.update(cx_rear=H - 1 - p["cy_rear"], cy_rear=p["cx_rear"],
                       roll_front=_wrap(p["roll_front"] - math.pi / 2),
                       roll_rear=_wrap(p["roll_rear"] - math.pi / 2))
            return self._replace(width=H, height=W, **upd)
        elif self.model == "learned":
            ex, ey, ax, ay = p["ellipse"]
            upd["ellipse"] = [-ey, ex, ay, ax]
        mount = _compose(self._mount, _transform(_RZ90.T))
        return self._replace(width=H, height=W, mount=mount, **upd)

    def with_mount(self, mount) -> "Camera":
        """The same camera at another robot-from-optical mount (4x4)."""
        return self._replace(mount=mount)

    def lens(self, which: str) -> "Camera":
        """One lens of a ``dual_fisheye`` camera as a ``kannala_brandt`` camera.

        The lens camera keeps the full image size and pixel coordinates; its optical frame is
        the lens's own (rolled by ``lens_roll``; the rear one yawed by pi), so its mount is
        ``mount @ cam_from_lens``.  Its max_theta and lens circle carry over.
        """
        if self.model != "dual_fisheye":
            raise ValueError(f"lens() needs a dual_fisheye camera, this one is {self.model}")
        if which not in ("front", "rear"):
            raise ValueError(f"lens must be 'front' or 'rear', got {which!r}")
        p = self.params
        L = self._lens_from_cam(which)
        cx, cy = (p["cx"], p["cy"]) if which == "front" else (p["cx_rear"], p["cy_rear"])
        q = {k: p[k] for k in ("fx", "fy", "k1", "k2", "k3", "k4", "max_theta", "rd_max")}
        q.update(cx=cx, cy=cy)
        mount = _compose(self._mount, _transform(L.T))
        return Camera("kannala_brandt", self.width, self.height, q, mount, f"{self.name}_{which}", self.description)

    @classmethod
    def side_by_side(cls, front: "Camera", rear: "Camera") -> "Camera":
        """Two images of one ``dual_fisheye`` camera put side by side: ``front``'s image on the left
        (its front lens kept), ``rear``'s on the right (its rear lens kept, its centre shifted by
        ``front.width``).  Both are the same physical camera after their own crop / rotate / resize
        steps (GS ingest's two upright lens crops): they must agree on the mount, the focal lengths
        and the lens model; each keeps its own lens roll.  The result is ``front.width +
        rear.width`` by their (common) height; each pixel still belongs to the nearer lens centre."""
        for c in (front, rear):
            if c.model != "dual_fisheye":
                raise ValueError(f"side_by_side needs dual_fisheye cameras, got {c.model}")
        if front.height != rear.height:
            raise ValueError(f"side_by_side: image heights differ ({front.height} vs {rear.height})")
        p, q = front.params, rear.params
        for k in ("fx", "fy", "k1", "k2", "k3", "k4", "max_theta", "rd_max"):
            a, b = p[k], q[k]
            if (a is None) != (b is None) or (a is not None and abs(a - b) > 1e-9 * max(1.0, abs(a))):
                raise ValueError(f"side_by_side: the two images disagree on {k} ({a} vs {b}): not one camera")
        if not np.array_equal(front._mount, rear._mount):
            raise ValueError("side_by_side: the two images have different mounts: not one camera")
        joined = front._replace(width=front.width + rear.width, cx_rear=q["cx_rear"] + front.width,
                                cy_rear=q["cy_rear"], roll_rear=q["roll_rear"])
        if joined.side_by_side_split() != front.width:
            raise ValueError("side_by_side: a lens centre is nearer the other image's pixels (the lens "
                             "centres must lie in their own images)")
        return joined

    def side_by_side_split(self) -> int | None:
        """A ``dual_fisheye`` whose front lens owns exactly the columns ``[0, s)`` and the rear lens
        the rest (two lens images side by side, ``side_by_side``): ``s``; None for any other camera.
        The depth network sees such a camera's lens images one at a time."""
        if self.model != "dual_fisheye":
            return None
        front = self.front_pixels()
        cols = np.asarray(front.all(axis=0))  # (W,) bool: columns wholly the front lens's
        s = int(cols.sum())
        if 0 < s < self.width and cols[:s].all() and not front[:, s:].any():
            return s
        return None

    def _lens_from_cam(self, which: str) -> np.ndarray:
        p = self.params
        if which == "front":
            return _rz(-p["roll_front"])
        return _compose(_transform(_rz(-p["roll_rear"])), _transform(_RY180))[:3, :3]

    # ------------------------------------------------------------------ pixels

    def pixel_grid(self, device=None, dtype=_F64) -> torch.Tensor:
        """(H, W, 2) pixel centres, ``[..., 0] = u``, ``[..., 1] = v``."""
        u = torch.arange(self.width, dtype=dtype, device=device)
        v = torch.arange(self.height, dtype=dtype, device=device)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return torch.stack([uu, vv], dim=-1)

    def ray_grid(self, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Unit rays (H, W, 3) float64 and validity (H, W) of every pixel centre (cached per device)."""
        key = ("rays", str(torch.device(device) if device is not None else torch.device("cpu")))
        if key not in self._cache:
            self._cache[key] = self.unproject(self.pixel_grid(device=device))
        return self._cache[key]

    def lens_sign(self, device=None) -> torch.Tensor:
        """(H, W) float64: +1 where a pixel's z-depth is measured along the optical z axis, -1 where
        along -z (the rear-lens pixels of a ``dual_fisheye``: each lens pixel's z-depth is along
        its own lens axis).  Pixels belong to the nearer lens centre."""
        key = ("sign", str(torch.device(device) if device is not None else torch.device("cpu")))
        if key not in self._cache:
            sign = torch.ones(self.height, self.width, dtype=_F64, device=device)
            if self.model == "dual_fisheye":
                sign = torch.where(self._front_pixels(self.pixel_grid(device=device)), sign, -sign)
            self._cache[key] = sign
        return self._cache[key]

    def front_pixels(self) -> np.ndarray:
        """dual_fisheye: (H, W) bool, the pixels that belong to the front lens (nearer its centre)."""
        return self._front_pixels(self.pixel_grid()).numpy()

    def _front_pixels(self, uv: torch.Tensor) -> torch.Tensor:
        """dual_fisheye: True where a pixel belongs to the front lens (nearer its centre)."""
        (fcx, fcy), (rcx, rcy) = self._lens_centres()
        df = (uv[..., 0] - fcx) ** 2 + (uv[..., 1] - fcy) ** 2
        dr = (uv[..., 0] - rcx) ** 2 + (uv[..., 1] - rcy) ** 2
        return df <= dr

    def valid_mask(self, device=None) -> torch.Tensor:
        """(H, W) bool: pixels that see the scene (inside the lens circle/ellipse and the FoV)."""
        return self.ray_grid(device)[1]

    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view in degrees, edge to edge of the valid pixels
        along the principal point's row / column (a dual fisheye or panorama gives ~360)."""
        out = []
        for axis, n in ((0, self.width), (1, self.height)):
            t = torch.linspace(-0.5, n - 0.5, 4 * n + 1, dtype=_F64)
            uv = torch.empty(t.shape[0], 2, dtype=_F64)
            uv[:, axis] = t
            uv[:, 1 - axis] = self.cy if axis == 0 else self.cx
            rays, ok = self.unproject(uv)
            if not ok.any():
                out.append(0.0)
                continue
            # signed angle in the plane of this image axis and the optical axis
            ang = torch.atan2(rays[ok][:, axis], rays[ok][:, 2])
            out.append(math.degrees(float(ang.max() - ang.min())))
        return out[0], out[1]

    # ------------------------------------------------------------------ projection

    def project(self, xyz, in_image: bool = True, compute_dtype: torch.dtype | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Points (..., 3) in the optical frame -> pixels (..., 2) and valid (...) bool.

        ``in_image=False`` skips the image-bounds test (the lens and FoV tests stay).
        ``compute_dtype=torch.float32`` trades precision (~1e-4 px) for speed in hot loops
        (closed-form models only; the default computes in float64).
        """
        P, out_dtype = _to64(xyz)
        if compute_dtype is not None:
            P = P.to(compute_dtype)
        if P.shape[-1] != 3:
            raise ValueError(f"points must have shape (..., 3), got {tuple(P.shape)}")
        if self.model == "dual_fisheye":
            uv, valid = self._project_dual(P, in_image)
        else:
            m, valid = self._project_normalised(P)
            uv = self._denormalise(m)
            if in_image:
                valid = valid & self._in_image(uv)
        return uv.to(out_dtype), valid

    def unproject(self, uv) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels (..., 2) -> unit rays (..., 3) in the optical frame and valid (...) bool.

        Invalid pixels get the ray (0, 0, 1); use ``valid``.
        """
        q, out_dtype = _to64(uv)
        if q.shape[-1] != 2:
            raise ValueError(f"pixels must have shape (..., 2), got {tuple(q.shape)}")
        if self.model == "dual_fisheye":
            rays, valid = self._unproject_dual(q)
        else:
            rays, valid = self._unproject_normalised(self._normalise(q))
        # a non-converged Newton solve may leave NaN/inf: hand out the optical axis instead
        rays = torch.where(valid[..., None], rays, torch.tensor([0.0, 0.0, 1.0], dtype=_F64, device=rays.device))
        return rays.to(out_dtype), valid

    def project_robot(self, xyz_robot, in_image: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """Points (..., 3) in the robot frame -> pixels and valid (applies the mount)."""
        P, out_dtype = _to64(xyz_robot)
        T = self.optical_from_robot.to(P.device)
        return self.project(geo.transform_points(T, P).to(out_dtype), in_image)

    # ------------------------------------------------------------------ internals

    def _normalise(self, uv: torch.Tensor, cx=None, cy=None) -> torch.Tensor:
        p = self.params
        cx = p["cx"] if cx is None else cx
        cy = p["cy"] if cy is None else cy
        return torch.stack([(uv[..., 0] - cx) / p["fx"], (uv[..., 1] - cy) / p["fy"]], dim=-1)

    def _denormalise(self, m: torch.Tensor, cx=None, cy=None) -> torch.Tensor:
        p = self.params
        cx = p["cx"] if cx is None else cx
        cy = p["cy"] if cy is None else cy
        return torch.stack([m[..., 0] * p["fx"] + cx, m[..., 1] * p["fy"] + cy], dim=-1)

    def _in_image(self, uv: torch.Tensor) -> torch.Tensor:
        u, v = uv[..., 0], uv[..., 1]
        return (u >= -0.5) & (u <= self.width - 0.5) & (v >= -0.5) & (v <= self.height - 0.5)

    def _project_normalised(self, P: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Optical-frame points -> normalised image coords m = ((u-cx)/fx, (v-cy)/fy), valid."""
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        p = self.params
        model = self.model
        if model == "pinhole":
            valid = z > 0
            zs = torch.where(valid, z, torch.ones_like(z))
            a, b = x / zs, y / zs
            r2 = a * a + b * b
            valid = valid & (r2 <= self._rho_lim ** 2)
            md = self._distort(a, b) if self._distorted else (a, b)
            return torch.stack(md, dim=-1), valid
        if model == "kannala_brandt":
            return self._kb_project(P)
        if model in ("ucm", "eucm"):
            alpha = p["alpha"]
            beta = 1.0 if model == "ucm" else p["beta"]
            d = torch.sqrt(beta * (x * x + y * y) + z * z)
            den = alpha * d + (1 - alpha) * z
            valid = (z > -self._w1 * d) & (den > 0)
            return torch.stack([_safe_div(x, den), _safe_div(y, den)], dim=-1), valid
        if model == "double_sphere":
            xi, alpha = p["xi"], p["alpha"]
            d1 = torch.sqrt(x * x + y * y + z * z)
            kz = xi * d1 + z
            d2 = torch.sqrt(x * x + y * y + kz * kz)
            den = alpha * d2 + (1 - alpha) * kz
            valid = (z > -self._w2 * d1) & (den > 0)
            return torch.stack([_safe_div(x, den), _safe_div(y, den)], dim=-1), valid
        if model == "equirectangular":
            d = torch.sqrt(x * x + y * y + z * z)
            phi = torch.atan2(x, z)
            s = torch.atan2(y, torch.sqrt(x * x + z * z))  # = -latitude (v grows downwards)
            return torch.stack([phi, s], dim=-1), d > 0
        if model == "learned":
            a, b = (t.to(device=P.device, dtype=P.dtype) for t in self._lines)
            n = torch.sqrt(x * x + y * y)
            valid = z > 0
            rho = n / torch.where(valid, z, torch.ones_like(z))
            # r / h(r) = rho with h = min of lines: r = min_k rho b_k / (1 - rho a_k) (a_k <= 0)
            r = (rho[..., None] * b / (1.0 - rho[..., None] * a)).amin(dim=-1)
            valid = valid & (r < 1.0)
            m = torch.stack([r * _safe_div(x, n), r * _safe_div(y, n)], dim=-1)
            return m, valid & self._in_ellipse(m)
        raise AssertionError(model)

    def _unproject_normalised(self, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mx, my = m[..., 0], m[..., 1]
        p = self.params
        model = self.model
        if model == "pinhole":
            if self._distorted:
                a, b, ok = self._undistort(mx, my)
            else:
                a, b, ok = mx, my, torch.ones_like(mx, dtype=torch.bool)
            ok = ok & (a * a + b * b <= self._rho_lim ** 2)
            ray = torch.stack([a, b, torch.ones_like(a)], dim=-1)
            return ray / ray.norm(dim=-1, keepdim=True), ok
        if model == "kannala_brandt":
            return self._kb_unproject(mx, my)
        if model in ("ucm", "eucm"):
            alpha = p["alpha"]
            beta = 1.0 if model == "ucm" else p["beta"]
            r2 = mx * mx + my * my
            arg = 1.0 - (2 * alpha - 1) * beta * r2
            ok = arg >= 0
            mz = (1.0 - beta * alpha * alpha * r2) / (alpha * torch.sqrt(arg.clamp_min(0)) + 1.0 - alpha)
            ray = torch.stack([mx, my, mz], dim=-1)
            ray = ray / ray.norm(dim=-1, keepdim=True)
            d = torch.sqrt(beta * (ray[..., 0] ** 2 + ray[..., 1] ** 2) + ray[..., 2] ** 2)
            return ray, ok & (ray[..., 2] > -self._w1 * d)
        if model == "double_sphere":
            xi, alpha = p["xi"], p["alpha"]
            r2 = mx * mx + my * my
            arg = 1.0 - (2 * alpha - 1) * r2
            ok = arg >= 0
            mz = (1.0 - alpha * alpha * r2) / (alpha * torch.sqrt(arg.clamp_min(0)) + 1.0 - alpha)
            arg2 = mz * mz + (1 - xi * xi) * r2
            ok = ok & (arg2 >= 0)
            fac = (mz * xi + torch.sqrt(arg2.clamp_min(0))) / (mz * mz + r2)
            ray = torch.stack([fac * mx, fac * my, fac * mz - xi], dim=-1)
            ray = ray / ray.norm(dim=-1, keepdim=True)
            return ray, ok & (ray[..., 2] > -self._w2)
        if model == "equirectangular":
            phi, s = mx, my
            ok = (phi.abs() <= math.pi) & (s.abs() <= math.pi / 2)
            cs = torch.cos(s)
            return torch.stack([cs * torch.sin(phi), torch.sin(s), cs * torch.cos(phi)], dim=-1), ok
        if model == "learned":
            a, b = (t.to(m.device) for t in self._lines)
            r = torch.sqrt(mx * mx + my * my)
            h = learned_height(r, a, b)
            ok = (r < 1.0) & (h > 0) & self._in_ellipse(m)
            ray = torch.stack([mx, my, torch.where(ok, h, torch.ones_like(h))], dim=-1)
            return ray / ray.norm(dim=-1, keepdim=True), ok
        raise AssertionError(model)

    def _in_ellipse(self, m: torch.Tensor) -> torch.Tensor:
        ex, ey, ax, ay = self.params["ellipse"]
        return ((m[..., 0] - ex) / ax) ** 2 + ((m[..., 1] - ey) / ay) ** 2 <= 1.0 + 1e-12

    # plumb_bob ---------------------------------------------------------------

    def _distort(self, a, b):
        p = self.params
        k1, k2, k3 = self._k
        p1, p2 = p["p1"], p["p2"]
        r2 = a * a + b * b
        g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = a * g + 2 * p1 * a * b + p2 * (r2 + 2 * a * a)
        yd = b * g + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b
        return xd, yd

    def _undistort(self, mx, my):
        """Solve distort(a, b) = (mx, my) by vectorised 2-D Newton (fixed cap, early exit)."""
        p = self.params
        k1, k2, k3 = self._k
        p1, p2 = p["p1"], p["p2"]
        a, b = mx.clone(), my.clone()
        for _ in range(_NEWTON_ITERS):
            r2 = a * a + b * b
            g = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dg = k1 + r2 * (2 * k2 + 3 * k3 * r2)
            fx_ = a * g + 2 * p1 * a * b + p2 * (r2 + 2 * a * a) - mx
            fy_ = b * g + p1 * (r2 + 2 * b * b) + 2 * p2 * a * b - my
            j11 = g + 2 * a * a * dg + 2 * p1 * b + 6 * p2 * a
            j12 = 2 * a * b * dg + 2 * p1 * a + 2 * p2 * b
            j22 = g + 2 * b * b * dg + 6 * p1 * b + 2 * p2 * a
            det = j11 * j22 - j12 * j12
            det = torch.where(det.abs() < 1e-15, torch.full_like(det, 1e-15), det)
            da = (j22 * fx_ - j12 * fy_) / det
            db = (j11 * fy_ - j12 * fx_) / det
            a, b = a - da, b - db
            if bool((da.abs().max() if da.numel() else 0) < 1e-14) and bool(
                    (db.abs().max() if db.numel() else 0) < 1e-14):
                break
        xd, yd = self._distort(a, b)
        ok = ((xd - mx).abs() < _NEWTON_TOL) & ((yd - my).abs() < _NEWTON_TOL) & torch.isfinite(a) & torch.isfinite(b)
        return a, b, ok

    # Kannala-Brandt ------------------------------------------------------------

    def _kb_project(self, P: torch.Tensor):
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        rho = torch.sqrt(x * x + y * y)
        theta = torch.atan2(rho, z)  # in [0, pi]: works beyond 90 deg incidence
        rd = _poly_odd(theta, self._k)
        valid = (theta <= self._theta_lim + 1e-12) & (rd <= self._rd_lim + 1e-12) & ((rho > 0) | (z > 0))
        s = _safe_div(rd, rho)
        return torch.stack([s * x, s * y], dim=-1), valid

    def _kb_unproject(self, mx, my):
        rd = torch.sqrt(mx * mx + my * my)
        ok = rd <= self._rd_lim + 1e-12
        if any(self._k):
            theta, conv = self._kb_solve(rd.clamp(max=self._rd_lim))
            ok = ok & conv
        else:
            theta = rd
        st = torch.sin(theta)
        s = _safe_div(st, rd)
        return torch.stack([s * mx, s * my, torch.cos(theta)], dim=-1), ok

    def _kb_solve(self, rd: torch.Tensor):
        """theta with theta_d(theta) = rd on [0, theta_lim]: Newton safeguarded by bisection."""
        k = self._k
        lo = torch.zeros_like(rd)
        hi = torch.full_like(rd, self._theta_lim)
        theta = rd.clamp(max=self._theta_lim)
        for _ in range(_NEWTON_ITERS):
            f = _poly_odd(theta, k) - rd
            lo = torch.where(f < 0, theta, lo)
            hi = torch.where(f > 0, theta, hi)
            df = _poly_odd_deriv(theta, k)
            step = f / torch.where(df > 0, df, torch.ones_like(df))
            new = theta - step
            bad = (df <= 0) | (new < lo) | (new > hi)
            new = torch.where(bad, 0.5 * (lo + hi), new)
            delta = (new - theta).abs()
            theta = new
            if not delta.numel() or bool(delta.max() < 1e-14):
                break
        conv = (_poly_odd(theta, k) - rd).abs() < _NEWTON_TOL
        return theta, conv

    # dual fisheye --------------------------------------------------------------

    def _lens_centres(self):
        p = self.params
        return (p["cx"], p["cy"]), (p["cx_rear"], p["cy_rear"])

    def _project_dual(self, P: torch.Tensor, in_image: bool):
        # Both lenses share rho = |(x, y)| and |z| (the rear one is the front turned by pi about
        # y, then each is rolled about its axis), so one atan2 serves both incidences.
        p = self.params
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        rho = torch.sqrt(x * x + y * y)
        theta_f = torch.atan2(rho, z)
        theta_r = math.pi - theta_f
        (fcx, fcy), (rcx, rcy) = self._lens_centres()
        out = []
        for theta, sx, cx, cy, roll in ((theta_f, 1.0, fcx, fcy, p["roll_front"]),
                                        (theta_r, -1.0, rcx, rcy, p["roll_rear"])):
            rd = _poly_odd(theta, self._k)
            valid = (theta <= self._theta_lim + 1e-12) & (rd <= self._rd_lim + 1e-12) & (rho > 0)
            s, c = geo.portable_sincos(roll)
            # lens coordinates: Rz(-roll) applied to (sx * x, y)
            xl = c * sx * x + s * y
            yl = -s * sx * x + c * y
            k = _safe_div(rd, rho)
            uv = torch.stack([k * xl * p["fx"] + cx, k * yl * p["fy"] + cy], dim=-1)
            if in_image:
                valid = valid & self._in_image(uv)
            out.append((uv, valid, theta))
        (uv_f, ok_f, th_f), (uv_r, ok_r, th_r) = out
        # the rear lens wins where only it sees the point, or it sees it more centrally
        take = ok_r & (~ok_f | (th_r < th_f))
        # on the optical axis (rho = 0) only the lens it points into sees it, at its centre
        on_f = (rho == 0) & (z > 0)
        on_r = (rho == 0) & (z < 0)
        uv = torch.where(take[..., None], uv_r, uv_f)
        uv = torch.where(on_f[..., None], torch.stack([torch.full_like(x, fcx), torch.full_like(x, fcy)], -1), uv)
        uv = torch.where(on_r[..., None], torch.stack([torch.full_like(x, rcx), torch.full_like(x, rcy)], -1), uv)
        valid = ok_f | ok_r
        if in_image:
            valid = valid | (on_f & self._in_image(uv)) | (on_r & self._in_image(uv))
        else:
            valid = valid | on_f | on_r
        return uv, valid

    def _unproject_dual(self, uv: torch.Tensor):
        (fcx, fcy), (rcx, rcy) = self._lens_centres()
        # Each pixel belongs to the nearer lens centre (robust to crops and rotations).
        front = self._front_pixels(uv)
        p = self.params
        mx = (uv[..., 0] - torch.where(front, fcx, rcx)) / p["fx"]
        my = (uv[..., 1] - torch.where(front, fcy, rcy)) / p["fy"]
        ray_l, ok = self._kb_unproject(mx, my)
        Lf = torch.as_tensor(self._lens_from_cam("front"), dtype=_F64, device=uv.device)
        Lr = torch.as_tensor(self._lens_from_cam("rear"), dtype=_F64, device=uv.device)
        ray = torch.where(front[..., None], ray_l @ Lf, ray_l @ Lr)  # cam = L^T lens (row vectors)
        return ray, ok


# ----------------------------------------------------------------------------


def backproject(depth, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project z-depth images through a camera into its optical frame.

    Args:
        depth: (..., H, W) z-depth (m), tensor or array (float16 allowed); NaN / inf / <= 0
            means no depth.
        camera: the camera that took the images (H, W must match).
    Returns:
        points (..., H, W, 3) in the optical frame (float32, or float64 for float64 depth),
        NaN where invalid; valid (..., H, W) bool: the pixel sees the scene (lens circle, FoV),
        the depth is finite and > 0, and the ray has z > 0 (a z-depth exists).  For a
        ``dual_fisheye`` each pixel's z-depth is along its own lens axis (-z for the rear lens,
        see ``Camera.lens_sign``), so both lenses back-project, each up to 90 deg incidence.
    Apply ``camera.mount`` (robot-from-optical) with ``geometry.transform_points`` for robot-frame points.
    """
    d = depth if isinstance(depth, torch.Tensor) else torch.as_tensor(np.asarray(depth))
    if d.shape[-2:] != (camera.height, camera.width):
        raise ValueError(f"depth images are {tuple(d.shape[-2:])} (H, W) but the camera is "
                         f"{camera.height}x{camera.width}")
    out_dtype = _F64 if d.dtype == _F64 else torch.float32
    d = d.to(out_dtype)
    rays, ray_ok = camera.ray_grid(d.device)
    rz = rays[..., 2] * camera.lens_sign(d.device)  # along the pixel's own lens axis
    ray_ok = ray_ok & (rz > 1e-12)
    scale = (rays / torch.where(ray_ok, rz, torch.ones_like(rz))[..., None]).to(out_dtype)  # z = 1 rays
    valid = ray_ok & torch.isfinite(d) & (d > 0)
    pts = scale * d[..., None]
    pts = torch.where(valid[..., None], pts, torch.full_like(pts, float("nan")))
    return pts, valid


# ----------------------------------------------------------------------------


def bench() -> dict:
    """Figures for ``make bench``: ray-grid and projection speed of the project's cameras (CPU)."""
    def root_yaml(name):
        return shipped_manifest("cameras", name)

    def best(fn, reps=3):
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return min(ts)

    out: dict[str, float] = {}
    for name in ("theta_s_raw", "recon_elp_640", "kitti_00_cam2"):
        c = Camera.from_manifest(load_camera(root_yaml(f"{name}.yaml")))
        g = c.pixel_grid()
        out[f"unproject_{name}_{c.width}x{c.height}_ms"] = 1e3 * best(lambda c=c, g=g: c.unproject(g))
    src = Camera.from_manifest(load_camera(root_yaml("recon_elp_640.yaml"))).resize(416, 128)
    depth = torch.rand(32, 128, 416) * 5 + 0.5
    backproject(depth[:1], src)  # fill the ray cache
    out["backproject_416x128_frames_per_s"] = 32 / best(lambda: backproject(depth, src))
    pts = torch.randn(128 * 416 * 8, 3)
    for name in ("realsense_d435i", "elp_fisheye", "theta_s_spherical", "vizbot_cam"):
        c = Camera.from_manifest(load_camera(root_yaml(f"{name}.yaml")))
        out[f"project_{name}_mpoints_per_s"] = pts.shape[0] / 1e6 / best(lambda c=c: c.project(pts))
    return out
