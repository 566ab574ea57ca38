"""Routes and teleop-like drives.

A :class:`Route` is a smooth planar curve (straight pieces joined by circular arcs)
that starts at the odometry origin heading +x.  :func:`drive` plays a human-like
operator along it: speed wanders slowly around a nominal value and drops in turns,
the heading follows the route by pure pursuit with a slow lateral weave, commands
are issued at 10 Hz (zero-order hold) and the base answers with a first-order lag.
The result is sampled at the dataset's rate; measured velocities are finite
differences of the sampled poses (what odometry-derived velocities are), and the
commands are what the operator sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from exaug.pipeline.planar import wrap_angle


@dataclass
class Route:
    """Dense samples of a smooth route: xy (N, 2) m, heading (N,) rad, s (N,) m, curvature (N,) 1/m.

    ``corners``: the polyline vertices the arcs round off (start, corners..., end), (K, 2).
    ``turns``: one (s_start, s_end, signed angle rad) per arc (positive = left).
    """

    xy: np.ndarray
    heading: np.ndarray
    s: np.ndarray
    curvature: np.ndarray
    corners: np.ndarray
    turns: list

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def normal(self) -> np.ndarray:
        return np.stack([-np.sin(self.heading), np.cos(self.heading)], 1)

    def offset(self, d: float) -> "Route":
        """The parallel route ``d`` m to the left (negative: right), re-parametrised by arc length."""
        xy = self.xy + d * self.normal()
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        kappa = self.curvature / np.maximum(1.0 - d * self.curvature, 1e-6)
        corners = self.corners.copy()
        turns = []
        for s0, s1, ang in self.turns:
            i0, i1 = np.searchsorted(self.s, [s0, s1])
            i1 = min(i1, len(s) - 1)
            turns.append((float(s[i0]), float(s[i1]), ang))
        return Route(xy, self.heading.copy(), s, kappa, corners, turns)

    def shifted(self, d) -> "Route":
        """The same route translated by ``d`` (2,) m."""
        d = np.asarray(d, np.float64)
        return Route(self.xy + d, self.heading.copy(), self.s.copy(), self.curvature.copy(), self.corners + d,
                     list(self.turns))

    def distance_to(self, pts: np.ndarray, s_max: float | None = None) -> np.ndarray:
        """Distance (m) from points (M, 2) to the route samples (up to arc length ``s_max``)."""
        xy = self.xy if s_max is None else self.xy[self.s <= s_max]
        pts = np.asarray(pts, np.float64).reshape(-1, 2)
        out = np.empty(len(pts))
        for a in range(0, len(pts), 2048):  # bounded memory
            d = pts[a:a + 2048, None, :] - xy[None, ::2, :]
            out[a:a + 2048] = np.sqrt((d ** 2).sum(-1)).min(1)
        return out


def make_route(pieces: list[tuple], ds: float = 0.05) -> Route:
    """Build a route from ("line", length) and ("arc", signed angle rad, radius) pieces."""
    x = y = th = 0.0
    xs, ys, hs, ks = [0.0], [0.0], [0.0], [0.0]
    corners = [(0.0, 0.0)]
    turns = []
    s = 0.0
    for piece in pieces:
        if piece[0] == "line":
            L = float(piece[1])
            n = max(1, int(round(L / ds)))
            for i in range(1, n + 1):
                xs.append(x + math.cos(th) * L * i / n)
                ys.append(y + math.sin(th) * L * i / n)
                hs.append(th)
                ks.append(0.0)
            x, y = xs[-1], ys[-1]
            s += L
        elif piece[0] == "arc":
            ang, R = float(piece[1]), float(piece[2])
            sign = 1.0 if ang > 0 else -1.0
            # The polyline corner this arc rounds: tangent length R tan(|a|/2) along the heading.
            tl = R * math.tan(abs(ang) / 2)
            corners.append((x + tl * math.cos(th), y + tl * math.sin(th)))
            cxc, cyc = x - sign * R * math.sin(th), y + sign * R * math.cos(th)
            L = abs(ang) * R
            n = max(2, int(round(L / ds)))
            s0 = s
            for i in range(1, n + 1):
                a = th + ang * i / n
                xs.append(cxc + sign * R * math.sin(a))
                ys.append(cyc - sign * R * math.cos(a))
                hs.append(a)
                ks.append(sign / R)
            th += ang
            x, y = xs[-1], ys[-1]
            s += L
            turns.append((s0, s, ang))
        else:  # pragma: no cover
            raise ValueError(piece)
    corners.append((x, y))
    xy = np.stack([xs, ys], 1)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    sarr = np.concatenate([[0.0], np.cumsum(seg)])
    return Route(xy, np.array(hs), sarr, np.array(ks), np.array(corners), turns)


@dataclass
class Drive:
    """A recorded drive, sampled at the dataset rate (T frames).

    time (T,) s from 0; pose (T, 3) [x, y, yaw] odometry frame; vel (T, 2) measured [v m/s,
    w rad/s] (finite differences of the poses); cmd (T, 2) operator command in force at the
    frame; dense (M, 3) poses at the simulation rate (for collision checks).
    """

    time: np.ndarray
    pose: np.ndarray
    vel: np.ndarray
    cmd: np.ndarray
    dense: np.ndarray
    accel: np.ndarray  # (T,) forward acceleration m/s^2 (from the measured speed)


def drive(route: Route, frames: int, rate: float, v_nom: float, v_max: float, w_max: float,
          rng: np.random.Generator, lookahead: float, weave: float, a_max: float = 0.8,
          a_lat: float = 1.0, tau_v: float = 0.25, tau_w: float = 0.15, dt: float = 0.01) -> Drive:
    """Simulate an operator driving ``route`` for ``frames`` frames at ``rate`` Hz."""
    duration = (frames - 1) / rate + 1.0 / rate  # one extra frame for the last finite difference
    n_steps = int(math.ceil(duration / dt)) + 1
    # Slow operator variations: speed wander and lateral weave, as smooth random sines.
    ph = rng.uniform(0, 2 * np.pi, 4)
    per = rng.uniform(5.0, 9.0, 2)
    lam = rng.uniform(4.0, 8.0, 2) * max(lookahead, 0.5)
    cmd_period = 0.1
    x = y = th = 0.0
    v, w = v_nom * 0.7, 0.0
    v_cmd, w_cmd = v, 0.0
    i_near = 0
    next_cmd = 0.0
    poses = np.empty((n_steps, 3))
    cmds = np.empty((n_steps, 2))
    N = len(route.s)
    for k in range(n_steps):
        t = k * dt
        if t >= next_cmd - 1e-9:
            next_cmd += cmd_period
            # nearest route sample, searching forward only
            j1 = min(N, i_near + 400)
            d2 = (route.xy[i_near:j1, 0] - x) ** 2 + (route.xy[i_near:j1, 1] - y) ** 2
            i_near += int(np.argmin(d2))
            s_here = route.s[i_near]
            s_t = s_here + lookahead
            it = min(N - 1, int(np.searchsorted(route.s, s_t)))
            wv = weave * (0.6 * math.sin(2 * math.pi * route.s[it] / lam[0] + ph[0])
                          + 0.4 * math.sin(2 * math.pi * route.s[it] / lam[1] + ph[1]))
            tx_ = route.xy[it, 0] - math.sin(route.heading[it]) * wv
            ty_ = route.xy[it, 1] + math.cos(route.heading[it]) * wv
            # speed: wander, and slow down for the sharpest curvature within the next ~2 s
            v_want = v_nom * (1.0 + 0.12 * math.sin(2 * math.pi * t / per[0] + ph[2])
                              + 0.05 * math.sin(2 * math.pi * t / per[1] + ph[3]))
            ia = min(N - 1, int(np.searchsorted(route.s, s_here + max(2.0 * v, lookahead) + lookahead)))
            kmax = float(np.abs(route.curvature[i_near:ia + 1]).max()) if ia >= i_near else 0.0
            if kmax > 1e-6:
                v_want = min(v_want, math.sqrt(a_lat / kmax), 0.85 * w_max / kmax)
            v_want = min(v_want, v_max)
            v_cmd = float(np.clip(v_want, v_cmd - a_max * cmd_period, v_cmd + a_max * cmd_period))
            alpha = wrap_angle(math.atan2(ty_ - y, tx_ - x) - th)
            ld = math.hypot(tx_ - x, ty_ - y)
            w_cmd = float(np.clip(2.0 * max(v, 0.05) * math.sin(alpha) / max(ld, 1e-3), -w_max, w_max))
        poses[k] = (x, y, th)
        cmds[k] = (v_cmd, w_cmd)
        # base response (first-order lag), exact arc integration over dt
        v += (v_cmd - v) * min(1.0, dt / tau_v)
        w += (w_cmd - w) * min(1.0, dt / tau_w)
        if abs(w) > 1e-9:
            x += v / w * (math.sin(th + w * dt) - math.sin(th))
            y -= v / w * (math.cos(th + w * dt) - math.cos(th))
        else:
            x += v * dt * math.cos(th)
            y += v * dt * math.sin(th)
        th += w * dt
    times = np.arange(frames + 1) / rate
    ks = np.clip(np.round(times / dt).astype(int), 0, n_steps - 1)
    P = poses[ks].copy()
    C = cmds[ks]
    dtf = 1.0 / rate
    # measured velocities: central differences (forward at frame 0), speed along the heading
    vel = np.empty((frames, 2))
    for i in range(frames):
        a, b = (i - 1, i + 1) if i > 0 else (0, 1)
        span = (b - a) * dtf
        d = P[b, :2] - P[a, :2]
        vel[i, 0] = (d[0] * math.cos(P[i, 2]) + d[1] * math.sin(P[i, 2])) / span
        vel[i, 1] = (P[b, 2] - P[a, 2]) / span
    accel = np.gradient(vel[:, 0], dtf) if frames > 1 else np.zeros(frames)
    pose = P[:frames].copy()
    pose[:, 2] = wrap_angle(pose[:, 2])
    dense = poses[: ks[frames - 1] + 1]
    return Drive(times[:frames], pose, vel, C[:frames].copy(), dense, accel)
