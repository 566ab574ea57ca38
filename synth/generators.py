"""The three procedural world generators and their recording drives.

Each generator first lays out a route (so the world fits the recording), then
builds the scene around it, keeping every obstacle at least the robot radius plus
a margin away from the route, and finally drives the route and checks the drive
against the obstacle geometry (:meth:`World.clearance`).  All randomness comes from
``numpy.random.default_rng([seed, episode, kind])``, so a world and its drive are a
pure function of (kind, seed, episode, params).

* ``gs``    indoor: corridors with T junctions, rooms behind doorways, closed doors,
            pillars, furniture; floor, walls, ceiling.  TurtleBot, ~0.36 m/s.
* ``recon`` off-road: a gentle heightfield with a dirt trail, trees, rocks, bushes.
            Jackal, ~1 m/s.
* ``kitti`` road: a street grid with lanes, kerbs and sidewalks, facades, parked cars,
            poles.  A car in the right lane, ~8 m/s.
"""

from __future__ import annotations

import math

import numpy as np

from exaug.pipeline.errors import StageError
from exaug.synth.mesh import MeshBuilder, grid_rectangles
from exaug.synth.textures import MATERIALS as M
from exaug.synth.trajectory import Drive, Route, drive, make_route
from exaug.synth.world import World

KINDS = ("gs", "recon", "kitti")
_KIND_ID = {"gs": 1, "recon": 2, "kitti": 3}

#: Per kind: recording rate (Hz), nominal speed (m/s), robot defaults, drive tuning.
KIND_DEFAULTS = {
    "gs": {"rate": 3.0, "v_nom": 0.36, "radius": 0.18, "v_max": 0.5, "w_max": 1.5, "height": 0.45,
           "lookahead": 0.6, "weave": 0.04, "a_max": 0.5, "a_lat": 0.4},
    "recon": {"rate": 4.0, "v_nom": 0.95, "radius": 0.25, "v_max": 1.0, "w_max": 1.5, "height": 0.5,
              "lookahead": 1.5, "weave": 0.12, "a_max": 0.8, "a_lat": 0.6},
    "kitti": {"rate": 10.0, "v_nom": 8.0, "radius": 0.9, "v_max": 12.0, "w_max": 0.6, "height": 1.5,
              "lookahead": 7.0, "weave": 0.05, "a_max": 2.0, "a_lat": 2.5},
}


def first_turn_sign(seed: int, episode: int) -> int:
    """+1 (left) or -1 (right): alternates over episodes, so any two consecutive episodes turn both ways."""
    return 1 if (seed + episode) % 2 == 0 else -1


def world_params(kind: str, frames: int, robot: dict | None = None, clutter: float = 0.0) -> dict:
    """The JSON-able parameters a world is built from (stored in world.json).

    ``clutter``: obstacles per 10 m of recorded route placed *near* the route (the
    obstacle-density knob, :func:`_clutter`); 0 (the default) places none and leaves the
    parameters, the world and every written byte as they were without the knob."""
    d = dict(KIND_DEFAULTS[kind])
    if robot:
        for k in ("radius", "v_max", "w_max"):
            if robot.get(k) is not None:
                d[k] = float(robot[k])
    d["v_nom"] = min(d["v_nom"], 0.95 * d["v_max"])
    d["frames"] = int(frames)
    if clutter:
        if not clutter > 0:
            raise ValueError(f"clutter must be >= 0 obstacles per 10 m, got {clutter!r}")
        d["clutter"] = float(clutter)
    return d


def build_world(kind: str, seed: int, episode: int, params: dict) -> tuple[World, Route]:
    if kind not in KINDS:
        raise ValueError(f"unknown synthetic world kind {kind!r}; expected one of {', '.join(KINDS)}")
    k = int(params.get("world_redraw", 0))  # generate()'s redraw of a world no drive got through
    rng = np.random.default_rng([int(seed), int(episode), _KIND_ID[kind]] + ([k] if k else []))
    builder = {"gs": _build_gs, "recon": _build_recon, "kitti": _build_kitti}[kind]
    return builder(rng, seed, episode, params)


#: Redraws of a world (its layout and clutter) when no drive through it stays collision-free.
WORLD_REDRAWS = 4


def generate(kind: str, seed: int, episode: int, params: dict, tries: int = 4) -> tuple[World, Drive]:
    """Build the world and its recording drive; the drive is checked collision-free.

    A world whose every drive touches it (a robot wider than the generator's default in a narrow
    layout) is drawn again from another stream (``world_redraw`` k = 1..WORLD_REDRAWS, recorded
    in ``world.info``); worlds that had a drive keep their first draw, byte for byte."""
    redraws = WORLD_REDRAWS
    for k in range(redraws + 1):
        p = dict(params, world_redraw=k) if k else params
        world, route = build_world(kind, seed, episode, p)
        r = params["radius"]
        heights = (0.1, 0.5 * params["height"], params["height"])
        weave = params["weave"]
        rng = np.random.default_rng([int(seed), int(episode), _KIND_ID[kind], 99])
        for _ in range(tries):
            dr = drive(route, params["frames"], params["rate"], params["v_nom"], params["v_max"], params["w_max"],
                       rng, params["lookahead"], weave, a_max=params["a_max"], a_lat=params["a_lat"])
            pts = dr.dense[::5, :2]
            clear = world.clearance(pts, heights=heights)
            if float(clear.min()) >= r + 0.02:
                world.info["min_clearance_m"] = round(float(clear.min()), 4)
                if k:
                    world.info["world_redraw"] = k
                return world, dr
            weave *= 0.5  # a tighter line, then try again

    raise StageError(f"synth {kind} seed {seed} episode {episode}: no collision-free drive "
                     f"(min clearance {clear.min():.3f} m < robot radius {r} m"
                     f", in {redraws + 1} draws of the world)")


def _route_pieces(kind: str, rng, sign: int, D: float):
    """Straight pieces and turns covering at least ``D`` m, the first turn at ~30 % of it."""
    if kind == "gs":
        R = 0.7
        a1 = sign * math.pi / 2
        a2 = -a1 if rng.random() < 0.6 else a1
        l1 = max(0.6, 0.3 * D)
        return [("line", l1), ("arc", a1, R), ("line", max(1.2, 0.3 * D)), ("arc", a2, R),
                ("line", max(2.0, 0.6 * D) + 4.0)]
    if kind == "recon":
        R1, R2 = rng.uniform(3.0, 5.0, 2)
        a1 = sign * math.radians(rng.uniform(40, 75))
        a2 = -sign * math.radians(rng.uniform(30, 70))
        return [("line", max(1.0, 0.25 * D)), ("arc", a1, R1), ("line", max(1.0, 0.15 * D)), ("arc", a2, R2),
                ("line", max(4.0, 0.6 * D) + 8.0)]
    R = 11.0
    return [("line", max(15.0, 0.35 * D)), ("arc", sign * math.pi / 2, R), ("line", max(20.0, 0.8 * D) + 30.0)]


def _clear_of(route: Route, pts, need: float) -> bool:
    return bool(route.distance_to(np.asarray(pts).reshape(-1, 2)).min() >= need)


def _rect_outline(cx, cy, sx, sy, yaw=0.0, step=0.1):
    """Points along a rectangle's outline (for clearance tests), (K, 2)."""
    hx, hy = sx / 2, sy / 2
    nx, ny = max(2, int(sx / step) + 1), max(2, int(sy / step) + 1)
    a = np.linspace(-hx, hx, nx)
    b = np.linspace(-hy, hy, ny)
    pts = np.concatenate([np.stack([a, np.full(nx, -hy)], 1), np.stack([a, np.full(nx, hy)], 1),
                          np.stack([np.full(ny, -hx), b], 1), np.stack([np.full(ny, hx), b], 1)])
    c, s = math.cos(yaw), math.sin(yaw)
    return pts @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _circle_outline(cx, cy, r, n=16):
    a = np.arange(n) * 2 * math.pi / n
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)


class _Grid:
    """A 2D raster of the layout (x along columns, y along rows), res m per cell."""

    def __init__(self, lo, hi, res):
        self.lo = np.floor(np.asarray(lo) / res) * res
        self.res = res
        self.W = int(math.ceil((hi[0] - self.lo[0]) / res)) + 1
        self.H = int(math.ceil((hi[1] - self.lo[1]) / res)) + 1

    def mask(self):
        return np.zeros((self.H, self.W), bool)

    def fill_rect(self, m, x0, x1, y0, y1):
        c0 = int(round((min(x0, x1) - self.lo[0]) / self.res))
        c1 = int(round((max(x0, x1) - self.lo[0]) / self.res))
        r0 = int(round((min(y0, y1) - self.lo[1]) / self.res))
        r1 = int(round((max(y0, y1) - self.lo[1]) / self.res))
        m[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = True

    def dilate(self, m, dist):
        import cv2  # lazy: loads cv2

        k = int(math.ceil(dist / self.res))
        if k <= 0:
            return m.copy()
        ker = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * k + 1, 2 * k + 1))
        return cv2.dilate(m.astype(np.uint8), ker).astype(bool)

    def rects(self, m):
        """World-space boxes (x0, x1, y0, y1) covering the True cells."""
        out = []
        for r0, r1, c0, c1 in grid_rectangles(m):
            out.append((self.lo[0] + c0 * self.res, self.lo[0] + c1 * self.res,
                        self.lo[1] + r0 * self.res, self.lo[1] + r1 * self.res))
        return out


def _leg_rect(a, b, half_w, ext0, ext1):
    """Axis-aligned rectangle (x0, x1, y0, y1) around the leg a->b (axis-aligned legs)."""
    d = np.asarray(b) - np.asarray(a)
    L = np.linalg.norm(d)
    u = d / max(L, 1e-9)
    p0 = np.asarray(a) - u * ext0
    p1 = np.asarray(b) + u * ext1
    n = np.array([-u[1], u[0]])
    pts = np.stack([p0 + n * half_w, p0 - n * half_w, p1 + n * half_w, p1 - n * half_w])
    return (pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max())


def _snap(c):
    """Corners of an axis-aligned route, snapped to the axes they lie on (floating-point tidy)."""
    return np.round(np.asarray(c, float), 6)


#: Per kind: (lateral spread of the clutter's near edge beyond its minimum [m], cylinder radius
#: range [m], box side range [m], height range [m], materials).
CLUTTER_SHAPES = {
    "gs": (0.35, (0.08, 0.2), (0.25, 0.5), (0.4, 1.2), ("metal", "furniture_wood", "fabric_red", "concrete")),
    "recon": (0.6, (0.1, 0.3), (0.3, 0.6), (0.4, 1.2), ("rock", "bush", "bark")),
    "kitti": (1.5, (0.12, 0.3), (0.4, 0.8), (0.6, 1.2), ("pole_metal", "sign", "concrete")),
}
#: Gap [m] between the route (the recording's centre line) plus the robot's radius and its weave,
#: and the nearest clutter surface: the recorded drive stays collision-free (generate() checks
#: r + 0.02) while the clutter stands inside every r_s the trainer samples above r + weave + 0.05 m.
CLUTTER_GAP = 0.05


def _clutter(mb: MeshBuilder, kind: str, route: Route, P: dict, seed: int, episode: int,
             ground=None, inside=None) -> int:
    """Place ``P["clutter"]`` obstacles per 10 m of the recorded route beside it; returns how many stood.

    Candidates are drawn from their own stream (``[seed, episode, kind, 77]``, a fixed number of
    draws each), so a world without clutter consumes none of the generator's randomness, and a
    higher density tries a superset of a lower one's candidates: the count near the route never
    falls as the density grows.  A candidate stands at arc length s along the driven part of the
    route, on either side, its nearest surface ``r + weave + CLUTTER_GAP`` to that plus
    ``CLUTTER_SHAPES[kind][0]`` m from the route; it is dropped when it comes closer than that
    anywhere, overlaps an earlier one, or leaves the free space (``inside(points)`` false).
    ``ground(x, y)`` is the terrain height (default 0)."""
    density = float(P.get("clutter", 0.0))
    if density <= 0:
        return 0
    spread, rad_rng, side_rng, h_rng, mats = CLUTTER_SHAPES[kind]
    k = int(P.get("world_redraw", 0))  # generate()'s redraw of a world no drive got through
    rng = np.random.default_rng([int(seed), int(episode), _KIND_ID[kind], 77] + ([k] if k else []))
    D = P["frames"] / P["rate"] * P["v_nom"]
    lo = P["radius"] + P["weave"] + CLUTTER_GAP
    n = int(round(density * D / 10.0))
    normal = route.normal()
    placed: list[tuple[float, float, float]] = []
    for _ in range(n):
        s, side, d, box, r_, sx, sy, h, yaw, mi = (
            rng.uniform(min(1.0, 0.2 * D), D), 1.0 if rng.random() < 0.5 else -1.0, rng.uniform(0.0, spread),
            rng.random() < 0.5, rng.uniform(*rad_rng), rng.uniform(*side_rng), rng.uniform(*side_rng),
            rng.uniform(*h_rng), rng.uniform(-math.pi, math.pi), int(rng.integers(0, len(mats))))
        i = min(len(route.s) - 1, int(np.searchsorted(route.s, s)))
        half = 0.5 * math.hypot(sx, sy) if box else r_
        c = route.xy[i] + normal[i] * side * (lo + d + half)
        outline = _rect_outline(c[0], c[1], sx, sy, yaw, 0.05) if box else _circle_outline(c[0], c[1], r_)
        if not _clear_of(route, outline, lo):
            continue
        if inside is not None and not bool(np.all(inside(outline))):
            continue
        if any(math.hypot(c[0] - x, c[1] - y) < half + q + 0.1 for x, y, q in placed):
            continue
        z = 0.0 if ground is None else float(ground(np.array(c[0]), np.array(c[1])))
        mat = M[mats[mi]]
        if box:
            mb.box((c[0], c[1], z + h / 2 - 0.05), (sx, sy, h + 0.1), mat, yaw=yaw)
        else:
            mb.vcylinder(c[0], c[1], z - 0.05, z + h, r_, mat, 14)
        placed.append((float(c[0]), float(c[1]), half))
    return len(placed)


def path_obstacle_proximity(world: World, poses, r_s, window: int,
                            heights: tuple[float, ...] = (0.1, 0.3, 0.5)) -> dict:
    """How often a trajectory passes within r_s of an obstacle of ``world``.

    ``poses`` (T, 3) planar [x, y, yaw] in the world's (odometry) frame; ``r_s`` one radius or a
    list [m]; ``window`` frames per goal path (the evaluation's I_c -> I_g horizon).  A pose is
    *near* when the horizontal distance from the vertical segment above it (sampled at
    ``heights`` m above the ground, the body band) to the nearest obstacle surface is below r_s.
    Returns {"r_s": [...], "frames": [fraction of poses near], "paths": [fraction of the T - window
    goal paths (frames k+1..k+window) with a near pose], "n_frames", "n_paths", "min_clearance_m"}."""
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    radii = [float(r) for r in np.atleast_1d(r_s)]
    clear = world.clearance(poses[:, :2], heights=heights) if len(poses) else np.zeros(0)
    n_paths = max(0, len(poses) - int(window))
    frames, paths = [], []
    for r in radii:
        near = clear < r
        frames.append(float(near.mean()) if len(near) else 0.0)
        if n_paths:
            c = np.concatenate([[0], np.cumsum(near)])
            k = np.arange(n_paths)
            paths.append(float(((c[k + int(window) + 1] - c[k + 1]) > 0).mean()))
        else:
            paths.append(0.0)
    return {"r_s": radii, "frames": frames, "paths": paths, "n_frames": int(len(poses)), "n_paths": int(n_paths),
            "min_clearance_m": float(clear.min()) if len(clear) else None}


# ----------------------------------------------------------------------------- GS (indoor)

#: Wall thickness of the GS corridors and rooms [m].
GS_WALL_T = 0.15


def _build_gs(rng, seed, episode, P):
    """An indoor world around a fresh route: corridors (T junctions), rooms behind doorways,
    closed doors, pillars, furniture and the optional clutter; (World, Route).

    Every part draws from ``rng`` in the order below (the order is the world: a reordering
    changes every later draw and so every byte); ``P`` is :func:`world_params`' dict."""
    sign = first_turn_sign(seed, episode)
    D = P["frames"] / P["rate"] * P["v_nom"]
    route = make_route(_route_pieces("gs", rng, sign, D))
    r = P["radius"]
    need = r + P["weave"] + 0.25
    width = float(rng.uniform(1.7, 2.3))
    hw = width / 2
    H = float(rng.uniform(2.5, 2.9))
    corners = _snap(route.corners)
    legs = list(zip(corners[:-1], corners[1:]))
    free_rects = _gs_corridors(rng, corners, legs, hw)
    rooms, doorways, doors = _gs_rooms(rng, legs, free_rects, hw)
    mb = MeshBuilder()
    g, free, walls = _gs_shell(mb, free_rects + rooms + doorways, doorways, H, seed)
    counts = {"rooms": len(rooms), "doors": _gs_doors(mb, doors, g, walls, route, need),
              "doorways": len(doorways), "pillars": 0, "furniture": 0}
    counts["pillars"] += _gs_wall_pillars(mb, rng, legs, hw, H, route, need)
    pillars, furniture = _gs_room_contents(mb, rng, rooms, H, route, need)
    counts["pillars"] += pillars
    counts["furniture"] += furniture
    counts["furniture"] += _gs_corridor_furniture(mb, rng, legs, hw, route, need)
    if P.get("clutter"):
        def inside(pts):
            """Whether each (K, 2) world-frame point [m] falls in a free (corridor, room, doorway) cell."""
            cols = np.clip(((pts[:, 0] - g.lo[0]) / g.res).astype(int), 0, g.W - 1)
            rows = np.clip(((pts[:, 1] - g.lo[1]) / g.res).astype(int), 0, g.H - 1)
            return free[rows, cols]

        counts["clutter"] = _clutter(mb, "gs", route, P, seed, episode, inside=inside)
    V, F, mats = mb.arrays()
    info = {"turns": [[float(a), float(b), float(c)] for a, b, c in route.turns], "corridor_width_m": width,
            "ceiling_m": H, **counts}
    return World("gs", int(seed), int(episode), P, V, F, mats, indoor=True, info=info), route


def _leg_frame(a, b):
    """(length [m], unit direction u (2,), left normal n (2,)) of the corridor leg a -> b (world xy)."""
    L = float(np.linalg.norm(b - a))
    u = (b - a) / max(L, 1e-9)
    return L, u, np.array([-u[1], u[0]])


def _gs_corridors(rng, corners, legs, hw):
    """The corridors' free rectangles (x0, x1, y0, y1) [m]: one per leg of ``corners`` (the route's
    (K, 2) snapped corners), ``hw`` to each side, then T-junction stubs where the corridor also
    continues straight past a corner (drawn per corner)."""
    free_rects = []
    for i, (a, b) in enumerate(legs):
        # the first leg reaches 2.5 m behind the start, the last 1 m past the end
        free_rects.append(_leg_rect(a, b, hw, 2.5 if i == 0 else hw, hw if i < len(legs) - 1 else 1.0))
    stubs = []
    for i in range(1, len(corners) - 1):
        if rng.random() < 0.75:
            a, b = corners[i - 1], corners[i]
            u = (b - a) / np.linalg.norm(b - a)
            stubs.append(_leg_rect(b, b + u * rng.uniform(1.5, 4.0), hw, hw, 0.0))
    return free_rects + stubs


def _overlaps(rect, others, pad):
    """Whether rectangle ``rect`` (x0, x1, y0, y1) [m] comes within ``pad`` m of any of ``others``."""
    x0, x1, y0, y1 = rect
    return any(x0 < o[1] + pad and x1 > o[0] - pad and y0 < o[3] + pad and y1 > o[2] - pad for o in others)


def _gs_rooms(rng, legs, free_rects, hw):
    """Rooms along both sides of each leg, behind doorways, and closed doors in the walls between.

    Returns (rooms, doorways, doors): rooms and doorways as rectangles (x0, x1, y0, y1) [m] (a
    doorway spans the wall between its corridor and its room); doors as (centre (2,), leg
    direction u (2,), side +1 left / -1 right), the leaf's place on the wall before
    :func:`_gs_doors` checks a wall is really behind it."""
    rooms, doorways, doors = [], [], []
    for a, b in legs:
        L, u, n = _leg_frame(a, b)
        for side in (1, -1):
            pos = float(rng.uniform(0.3, 1.2))
            while pos < L - 0.5:
                if rng.random() < 0.55:
                    rw, rd = rng.uniform(2.4, 4.2), rng.uniform(2.2, 3.8)
                    c0 = a + u * pos + n * side * (hw + GS_WALL_T)
                    p_far = c0 + n * side * rd + u * rw
                    room = (min(c0[0], p_far[0]), max(c0[0], p_far[0]), min(c0[1], p_far[1]), max(c0[1], p_far[1]))
                    # a wall's thickness from its own corridor, and clear of every other space
                    if not _overlaps(room, free_rects + rooms, GS_WALL_T - 0.02):
                        rooms.append(room)
                        dpos = pos + rng.uniform(0.4, rw - 1.3)
                        d0 = a + u * dpos + n * side * (hw - 0.01)
                        d1 = d0 + u * 0.9 + n * side * (GS_WALL_T + 0.02)
                        doorways.append((min(d0[0], d1[0]), max(d0[0], d1[0]), min(d0[1], d1[1]), max(d0[1], d1[1])))
                    pos += rw + 0.6
                else:
                    if rng.random() < 0.6:  # a closed door in the wall
                        doors.append((a + u * (pos + 0.45) + n * side * (hw - 0.02), u, side))
                    pos += rng.uniform(1.2, 2.5)
    return rooms, doorways, doors


def _gs_shell(mb, allfree, doorways, H, seed):
    """Walls around the free space (``allfree``: every corridor, room and doorway rectangle [m]),
    floor and ceiling (``H`` m) over the whole footprint, lintels over the ``doorways``.

    Returns (grid, free, walls): the 5 cm :class:`_Grid` of the footprint and its (rows, cols)
    bool masks of the free cells and of the wall cells (a wall thickness around the free ones)."""
    lo = np.min([[r_[0], r_[2]] for r_ in allfree], 0) - 0.6
    hi = np.max([[r_[1], r_[3]] for r_ in allfree], 0) + 0.6
    g = _Grid(lo, hi, 0.05)
    free = g.mask()
    for rect in allfree:
        g.fill_rect(free, *rect)
    walls = g.dilate(free, GS_WALL_T) & ~free
    for k, (x0, x1, y0, y1) in enumerate(g.rects(walls)):
        mat = M["wall_accent"] if (k * 7 + seed) % 5 == 0 else M["wall_plaster"]
        mb.aabox((x0, y0, 0.0), (x1, y1, H), mat)
    # Floor and ceiling over the whole footprint (walls hide the outside).
    x0, y0 = g.lo
    x1, y1 = g.lo + np.array([g.W, g.H]) * g.res
    mb.quad([(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)], M["floor_tiles"])
    mb.quad([(x0, y0, H), (x1, y0, H), (x1, y1, H), (x0, y1, H)], M["ceiling"])
    for (dx0, dx1, dy0, dy1) in doorways:
        mb.aabox((dx0, dy0, 2.05), (dx1, dy1, H), M["wall_plaster"])
    return g, free, walls


def _gs_doors(mb, doors, g, walls, route, need):
    """Closed door leaves (0.9 x 2 m) at ``doors`` (see :func:`_gs_rooms`); their number.

    A leaf is built only where a wall really is behind it (not across a junction: ``walls``, the
    grid ``g``'s wall mask) and it stays ``need`` m clear of the route."""
    n_doors = 0
    for c, u, side in doors:
        n = np.array([-u[1], u[0]]) * side
        behind = c[None, :] + n * 0.08 + u[None, :] * np.linspace(-0.45, 0.45, 10)[:, None]
        cols = np.clip(((behind[:, 0] - g.lo[0]) / g.res).astype(int), 0, g.W - 1)
        rows = np.clip(((behind[:, 1] - g.lo[1]) / g.res).astype(int), 0, g.H - 1)
        yaw = math.atan2(u[1], u[0])
        if walls[rows, cols].all() and _clear_of(route, _rect_outline(c[0], c[1], 0.9, 0.05, yaw), need):
            mb.box((c[0], c[1], 1.0), (0.9, 0.05, 2.0), M["door_wood"], yaw=yaw)
            n_doors += 1
    return n_doors


def _gs_wall_pillars(mb, rng, legs, hw, H, route, need):
    """Pillars (radius 0.14-0.22 m, floor to ceiling ``H``) half-embedded in the corridor walls,
    every 2.5-4 m along each leg on a random side, where ``need`` m clear of the route; their number."""
    n = 0
    for a, b in legs:
        L, u, nrm = _leg_frame(a, b)
        for pos in np.arange(rng.uniform(0.5, 1.5), L, rng.uniform(2.5, 4.0)):
            side = 1 if rng.random() < 0.5 else -1
            c = a + u * pos + nrm * side * (hw + 0.02)
            pr = float(rng.uniform(0.14, 0.22))
            if _clear_of(route, _circle_outline(c[0], c[1], pr), need):
                mb.vcylinder(c[0], c[1], 0.0, H, pr, M["concrete"], 16)
                n += 1
    return n


def _gs_room_contents(mb, rng, rooms, H, route, need):
    """Per room: a free-standing pillar in a big one (both sides over 3.2 m), then one to three
    pieces of furniture (table, cabinet, chair, sofa) inside its walls and ``need`` m clear of the
    route; (pillars, furniture) built."""
    pillars = furniture = 0
    for (rx0, rx1, ry0, ry1) in rooms:
        cx, cy = (rx0 + rx1) / 2, (ry0 + ry1) / 2
        if min(rx1 - rx0, ry1 - ry0) > 3.2 and rng.random() < 0.6:
            if _clear_of(route, _circle_outline(cx, cy, 0.2), need):
                mb.vcylinder(cx, cy, 0.0, H, 0.2, M["concrete"], 16)
                pillars += 1
        for _ in range(int(rng.integers(1, 4))):
            kind = rng.choice(["table", "cabinet", "chair", "sofa"])
            tx_ = rng.uniform(rx0 + 0.6, rx1 - 0.6)
            ty_ = rng.uniform(ry0 + 0.6, ry1 - 0.6)
            yaw = float(rng.choice([0.0, math.pi / 2]))
            if kind == "table":
                sx, sy, h = rng.uniform(0.8, 1.4), rng.uniform(0.6, 0.9), 0.74
            elif kind == "cabinet":
                sx, sy, h = rng.uniform(0.6, 1.2), 0.45, rng.uniform(1.0, 1.9)
            elif kind == "chair":
                sx, sy, h = 0.45, 0.45, 0.45
            else:
                sx, sy, h = rng.uniform(1.4, 1.9), 0.8, 0.45
            outline = _rect_outline(tx_, ty_, sx, sy, yaw)
            ok_room = (outline[:, 0].min() > rx0 + 0.05 and outline[:, 0].max() < rx1 - 0.05
                       and outline[:, 1].min() > ry0 + 0.05 and outline[:, 1].max() < ry1 - 0.05)
            if ok_room and _clear_of(route, outline, need):
                _furniture(mb, kind, tx_, ty_, sx, sy, h, yaw, rng)
                furniture += 1
    return pillars, furniture


def _gs_corridor_furniture(mb, rng, legs, hw, route, need):
    """Benches, bins and plants against the corridor walls, every 1.8-3 m along each leg on a
    random side, where ``need`` m clear of the route; their number."""
    n = 0
    for a, b in legs:
        L, u, nrm = _leg_frame(a, b)
        yaw = math.atan2(u[1], u[0])
        for pos in np.arange(rng.uniform(0.8, 2.0), L - 0.5, rng.uniform(1.8, 3.0)):
            side = 1 if rng.random() < 0.5 else -1
            kind = rng.choice(["bench", "bin", "plant"])
            depth = 0.4 if kind == "bench" else 0.36
            c = a + u * pos + nrm * side * (hw - depth / 2 - 0.02)
            if kind == "bench":
                outline = _rect_outline(c[0], c[1], 1.2, depth, yaw)
            else:
                outline = _circle_outline(c[0], c[1], depth / 2)
            if _clear_of(route, outline, need):
                _furniture(mb, kind, c[0], c[1], 1.2, depth, 0.45, yaw, rng)
                n += 1
    return n


def _furniture(mb: MeshBuilder, kind, x, y, sx, sy, h, yaw, rng):
    c, s = math.cos(yaw), math.sin(yaw)

    def at(dx, dy):
        return x + c * dx - s * dy, y + s * dx + c * dy

    def legs(inset, side, top):
        # four metal legs under a top of thickness ``top``, ``inset`` from its corners
        for ex in (-1, 1):
            for ey in (-1, 1):
                px, py = at(ex * (sx / 2 - inset), ey * (sy / 2 - inset))
                mb.box((px, py, (h - top) / 2), (side, side, h - top), M["metal"], yaw)

    if kind == "table":
        mb.box((x, y, h - 0.02), (sx, sy, 0.04), M["furniture_wood"], yaw)
        legs(0.05, 0.05, 0.04)
    elif kind == "cabinet":
        mb.box((x, y, h / 2), (sx, sy, h), M["furniture_wood"], yaw)
    elif kind == "chair":
        mb.box((x, y, h - 0.03), (sx, sy, 0.06), M["fabric_blue"], yaw)
        legs(0.03, 0.04, 0.06)
        bx, by = at(-sx / 2 + 0.03, 0.0)
        mb.box((bx, by, h + 0.25), (0.05, sy, 0.5), M["fabric_blue"], yaw)
    elif kind == "sofa":
        mb.box((x, y, h / 2), (sx, sy, h), M["fabric_red"], yaw)
        bx, by = at(0.0, -sy / 2 + 0.1)
        mb.box((bx, by, h + 0.2), (sx, 0.2, 0.4), M["fabric_red"], yaw)
    elif kind == "bench":
        mb.box((x, y, h - 0.03), (sx, sy, 0.06), M["furniture_wood"], yaw)
        for ex in (-1, 1):
            px, py = at(ex * (sx / 2 - 0.08), 0.0)
            mb.box((px, py, (h - 0.06) / 2), (0.06, sy - 0.04, h - 0.06), M["metal"], yaw)
    elif kind == "bin":
        mb.vcylinder(x, y, 0.0, 0.6, sy / 2, M["metal"], 14)
    elif kind == "plant":
        mb.vcylinder(x, y, 0.0, 0.35, sy / 2, M["concrete"], 14, r1=sy / 2 * 0.8)
        mb.blob((x, y, 0.7), (sy / 2, sy / 2, 0.4), M["leaves"], rng, 0.3)


# ----------------------------------------------------------------------------- RECON (off-road)


class _Terrain:
    """Gentle analytic heightfield: a few long waves plus small bumps (amplitudes in metres)."""

    def __init__(self, rng):
        self.k = []
        for wl, amp in ((18.0, 0.35), (9.0, 0.18), (4.5, 0.06), (1.8, 0.015)):
            ang = rng.uniform(0, 2 * math.pi)
            self.k.append((2 * math.pi / wl * math.cos(ang), 2 * math.pi / wl * math.sin(ang), amp,
                           rng.uniform(0, 2 * math.pi)))
        self.z0 = 0.0
        self.z0 = -float(self(np.zeros(1), np.zeros(1))[0])

    def __call__(self, x, y):
        z = np.full(np.shape(x), self.z0, dtype=np.float64)
        for kx, ky, amp, ph in self.k:
            z = z + amp * np.sin(kx * x + ky * y + ph)
        return z


def _build_recon(rng, seed, episode, P):
    sign = first_turn_sign(seed, episode)
    D = P["frames"] / P["rate"] * P["v_nom"]
    route = make_route(_route_pieces("recon", rng, sign, D))
    r = P["radius"]
    need = r + P["weave"] + 0.3
    terr = _Terrain(rng)
    mb = MeshBuilder()
    margin = 14.0
    lo = route.xy.min(0) - margin
    hi = route.xy.max(0) + margin
    res = 0.35
    xs = np.arange(lo[0], hi[0] + res, res)
    ys = np.arange(lo[1], hi[1] + res, res)
    X, Y = np.meshgrid(xs, ys)
    Z = terr(X, Y)
    cx = (xs[:-1] + xs[1:]) / 2
    cy = (ys[:-1] + ys[1:]) / 2
    CX, CY = np.meshgrid(cx, cy)
    dist = route.distance_to(np.stack([CX.ravel(), CY.ravel()], 1)).reshape(CX.shape)
    wob = 0.35 * np.sin(CX * 1.3 + CY * 0.7) + 0.25 * np.sin(CX * -0.5 + CY * 1.9)
    mats = np.where(dist + wob < 1.0, M["dirt"], M["grass"]).astype(np.int32)
    mb.heightfield(xs, ys, Z, mats)
    area = (hi[0] - lo[0]) * (hi[1] - lo[1])
    counts = {"trees": 0, "rocks": 0, "bushes": 0}
    for kind, density in (("trees", 0.02), ("rocks", 0.02), ("bushes", 0.03)):
        for _ in range(int(area * density)):
            x, y = rng.uniform(lo[0] + 1, hi[0] - 1), rng.uniform(lo[1] + 1, hi[1] - 1)
            if kind == "trees":
                tr = float(rng.uniform(0.08, 0.22))
                if not _clear_of(route, _circle_outline(x, y, tr), need):
                    continue
                z = float(terr(np.array(x), np.array(y)))
                th = float(rng.uniform(2.0, 4.5))
                mb.vcylinder(x, y, z - 0.2, z + th, tr, M["bark"], 10, r1=tr * 0.7)
                cr = float(rng.uniform(0.9, 2.0))
                if rng.random() < 0.5:
                    mb.blob((x, y, z + th + cr * 0.4), (cr, cr, cr * 0.9), M["leaves"], rng, 0.3)
                else:  # conifer
                    mb.vcylinder(x, y, z + th * 0.45, z + th + 2.0 * cr, cr, M["leaves"], 12, r1=0.02)
            elif kind == "rocks":
                rr = float(rng.uniform(0.15, 0.7))
                if not _clear_of(route, _circle_outline(x, y, rr * 1.3), need):
                    continue
                z = float(terr(np.array(x), np.array(y)))
                mb.blob((x, y, z + rr * 0.2), (rr * rng.uniform(0.8, 1.3), rr, rr * rng.uniform(0.5, 0.9)),
                        M["rock"], rng, 0.3)
            else:
                br = float(rng.uniform(0.3, 0.8))
                if not _clear_of(route, _circle_outline(x, y, br * 1.3), need):
                    continue
                z = float(terr(np.array(x), np.array(y)))
                mb.blob((x, y, z + br * 0.5), (br, br * rng.uniform(0.8, 1.2), br * 0.8), M["bush"], rng, 0.35)
            counts[kind] += 1
    if P.get("clutter"):
        counts["clutter"] = _clutter(mb, "recon", route, P, seed, episode, ground=terr)
    V, F, mats_ = mb.arrays()
    info = {"turns": [[float(a), float(b), float(c)] for a, b, c in route.turns], **counts}
    return World("recon", int(seed), int(episode), P, V, F, mats_, indoor=False, info=info), route


# ----------------------------------------------------------------------------- KITTI (road)


def _car(mb: MeshBuilder, x, y, yaw, mat):
    c, s = math.cos(yaw), math.sin(yaw)
    L, Wd = 4.3, 1.78
    mb.box((x, y, 0.68), (L, Wd, 0.76), mat, yaw)
    mb.box((x - 0.2 * c, y - 0.2 * s, 1.3), (2.3, Wd - 0.12, 0.48), M["glass"], yaw)
    for ex in (-1, 1):
        for ey in (-1, 1):
            px = x + c * ex * 1.35 - s * ey * (Wd / 2 - 0.1)
            py = y + s * ex * 1.35 + c * ey * (Wd / 2 - 0.1)
            ox, oy = -s * 0.12, c * 0.12
            mb.cylinder((px - ox, py - oy, 0.32), (px + ox, py + oy, 0.32), 0.32, M["tyre"], 12)


def _build_kitti(rng, seed, episode, P):
    sign = first_turn_sign(seed, episode)
    D = P["frames"] / P["rate"] * P["v_nom"]
    centre = make_route(_route_pieces("kitti", rng, sign, D))
    lane = 1.75
    route = centre.offset(-lane)  # drive on the right
    # The car starts at the odometry origin: move the street so its lane starts there.
    shift = -route.xy[0]
    centre, route = centre.shifted(shift), route.shifted(shift)
    r = P["radius"]
    need = r + P["weave"] + 0.35
    half_road, walk = 5.5, 3.5
    mb = MeshBuilder()
    corners = _snap(centre.corners)
    legs = list(zip(corners[:-1], corners[1:]))
    road_rects = []
    for i, (a, b) in enumerate(legs):
        road_rects.append(_leg_rect(a, b, half_road, 25.0 if i == 0 else half_road,
                                    half_road if i < len(legs) - 1 else 5.0))
    # Crossroads: the incoming street continues, and the outgoing one extends back.
    for i in range(1, len(corners) - 1):
        a, b, c2 = corners[i - 1], corners[i], corners[i + 1]
        u = (b - a) / np.linalg.norm(b - a)
        v = (c2 - b) / np.linalg.norm(c2 - b)
        road_rects.append(_leg_rect(b, b + u * 25.0, half_road, half_road, 0.0))
        road_rects.append(_leg_rect(b, b - v * 25.0, half_road, half_road, 0.0))
    allr = np.array(road_rects)
    lo = np.array([allr[:, 0].min(), allr[:, 2].min()]) - 20.0
    hi = np.array([allr[:, 1].max(), allr[:, 3].max()]) + 20.0
    g = _Grid(lo, hi, 0.25)
    road = g.mask()
    for rect in road_rects:
        g.fill_rect(road, *rect)
    near = g.dilate(road, walk)
    sidewalk = near & ~road
    band = g.dilate(road, walk + 10.0) & ~near
    x0, y0 = g.lo
    x1, y1 = g.lo + np.array([g.W, g.H]) * g.res
    mb.quad([(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)], M["asphalt"])
    for (a0, a1, b0, b1) in g.rects(sidewalk):
        mb.aabox((a0, b0, 0.0), (a1, b1, 0.15), M["sidewalk"])
    counts = {"buildings": 0, "parked_cars": 0, "poles": 0, "trees": 0, "lane_marks": 0}
    # Facades: building blocks of random width and height along the streets.
    for (a0, a1, b0, b1) in g.rects(band):
        long_x = (a1 - a0) >= (b1 - b0)
        L = (a1 - a0) if long_x else (b1 - b0)
        pos = 0.0
        while pos < L - 1e-6:
            w = min(float(rng.uniform(7.0, 16.0)), L - pos)
            if rng.random() < 0.85:
                h = float(rng.uniform(7.0, 18.0))
                mat = int(rng.choice([M["facade_brick"], M["facade_render"], M["facade_grey"]]))
                if long_x:
                    mb.aabox((a0 + pos, b0, 0.0), (a0 + pos + w, b1, h), mat)
                else:
                    mb.aabox((a0, b0 + pos, 0.0), (a1, b0 + pos + w, h), mat)
                counts["buildings"] += 1
            pos += w
    # Lane markings (dashed centre line) and parked cars on straight stretches.
    seg_ends = [0.0] + [t for tr in centre.turns for t in tr[:2]] + [centre.length]
    straights = [(seg_ends[i], seg_ends[i + 1]) for i in range(0, len(seg_ends) - 1, 2)]
    for k, (s0, s1) in enumerate(straights):
        # (the first street also runs 25 m behind the start)
        for s in np.arange(s0 + 1.5 - (27.0 if k == 0 else 0.0), s1 - 1.5, 9.0):
            i = int(np.searchsorted(centre.s, max(s, 0.0)))
            p, h = centre.xy[i] + min(s, 0.0) * np.array([math.cos(centre.heading[0]), math.sin(centre.heading[0])]), centre.heading[i]
            mb.box((p[0] + 1.5 * math.cos(h), p[1] + 1.5 * math.sin(h), 0.01), (3.0, 0.12, 0.02),
                   M["lane_paint"], yaw=h)
            counts["lane_marks"] += 1
    for s0, s1 in straights:
        for side in (1, -1):
            s = s0 + float(rng.uniform(2.0, 8.0))
            while s < s1 - 4.0:
                i = int(np.searchsorted(centre.s, s))
                p, h = centre.xy[i], centre.heading[i]
                n = np.array([-math.sin(h), math.cos(h)])
                q = p + n * side * 4.4
                near_corner = np.min(np.linalg.norm(corners[1:-1] - q, axis=1)) < 14.0 if len(corners) > 2 else False
                if rng.random() < 0.6 and not near_corner:
                    out = _rect_outline(q[0], q[1], 4.3, 1.8, h)
                    if _clear_of(route, out, need):
                        _car(mb, q[0], q[1], h, int(rng.choice([M["car_red"], M["car_silver"], M["car_blue"]])))
                        counts["parked_cars"] += 1
                s += float(rng.uniform(5.5, 10.0))
    # Poles (lamps and signs) and street trees on the sidewalk.
    for s0, s1 in straights:
        for side in (1, -1):
            for s in np.arange(s0 + rng.uniform(3, 10), s1, rng.uniform(14.0, 22.0)):
                i = int(np.searchsorted(centre.s, s))
                p, h = centre.xy[i], centre.heading[i]
                n = np.array([-math.sin(h), math.cos(h)])
                q = p + n * side * (half_road + 0.6)
                if not _clear_of(route, _circle_outline(q[0], q[1], 0.3), need):
                    continue
                if rng.random() < 0.6:
                    ph = float(rng.uniform(4.5, 7.0))
                    mb.vcylinder(q[0], q[1], 0.0, ph, 0.07, M["pole_metal"], 10)
                    arm = q - n * side * 0.9
                    mb.cylinder((q[0], q[1], ph), (arm[0], arm[1], ph), 0.05, M["pole_metal"], 8)
                    mb.box((arm[0], arm[1], ph - 0.08), (0.5, 0.25, 0.12), M["metal"], yaw=h)
                    counts["poles"] += 1
                elif rng.random() < 0.5:
                    mb.vcylinder(q[0], q[1], 0.0, 2.6, 0.04, M["pole_metal"], 8)
                    mb.box((q[0], q[1], 2.3), (0.05, 0.6, 0.6), M["sign"], yaw=h)
                    counts["poles"] += 1
                else:
                    t = q + n * side * 1.2
                    mb.vcylinder(t[0], t[1], 0.0, 3.0, 0.15, M["bark"], 10)
                    mb.blob((t[0], t[1], 4.2), (1.6, 1.6, 1.5), M["leaves"], rng, 0.3)
                    counts["trees"] += 1
    if P.get("clutter"):
        counts["clutter"] = _clutter(mb, "kitti", route, P, seed, episode)
    V, F, mats = mb.arrays()
    info = {"turns": [[float(a), float(b), float(c)] for a, b, c in route.turns], "lane_offset_m": -lane, **counts}
    return World("kitti", int(seed), int(episode), P, V, F, mats, indoor=False, info=info), route
