"""The Fig. 5 world: a narrow gap on the route and a wide way round (robot conditioning in closed loop).

One room (no randomness: the same bytes for every seed and episode).  The route runs straight
along +x from the origin; a partition crosses it at ``BARRIER_X`` with a gap of ``GAP_WIDTH``
centred on the route and an open way round on the left (+y) of ``ROUND_WIDTH``::

        y = ROOM_Y1  ----------------------------------------------  wall
                          way round (ROUND_WIDTH)
        y = PART_Y1            ||  partition (left part)
                               ||
        y = +GAP/2        - - - - - gap - - - - - - route (+x) - - -> goal
        y = -GAP/2             ||
                               ||  partition (right part, to the wall)
        y = ROOM_Y0  ----------------------------------------------  wall

The gap is narrower than a robot of r_s = 1.0 m (2 m) and wider than one of r_s = 0.2 m
(0.4 m) and than the Vizbot's own body (2 x 0.35 m), so the map's teleoperated recording
drives through it.  The paper's Fig. 5[a]: a robot conditioned on r_s = 1.0 "takes an
alternative path around the obstacle"; :func:`passage` names which way a driven path went.

Frames and units as everywhere in exaug: world x, y ground plane, z up; metres.
"""

from __future__ import annotations

import numpy as np

from exaug.synth.mesh import MeshBuilder
from exaug.synth.textures import MATERIALS as M
from exaug.synth.trajectory import make_route
from exaug.synth.world import World

KIND = "gap"
#: Room extent (m), wall height (m).
ROOM_X0, ROOM_X1, ROOM_Y0, ROOM_Y1, ROOM_H = -1.5, 11.5, -3.0, 4.6, 2.5
#: The partition: its near face's x, thickness, height (m; above the Vizbot camera's 0.55 m,
#: so the way round is not seen over it), the gap and the end of its left part.
BARRIER_X, BARRIER_T, BARRIER_H = 4.0, 0.3, 1.2
GAP_WIDTH = 1.1
PART_Y1 = 1.6
ROUND_WIDTH = ROOM_Y1 - PART_Y1  # 3.0 m: a 1 m robot passes with 0.5 m to spare
#: The route: straight along +x (the recording ends ``frames / rate * v_nom`` m along it).
ROUTE_M = 9.0
#: Recording and drive defaults, in the shape of exaug.synth.generators.KIND_DEFAULTS (GS-like).
DEFAULTS = {"rate": 3.0, "v_nom": 0.36, "radius": 0.18, "v_max": 0.5, "w_max": 1.5, "height": 0.45,
            "lookahead": 0.6, "weave": 0.0, "a_max": 0.5, "a_lat": 0.4}


def params(frames: int) -> dict:
    """The JSON-able parameters (world_params' shape) of the gap world's recording."""
    return dict(DEFAULTS, frames=int(frames))


def build_gap_world(P: dict) -> tuple[World, object]:
    """(World, Route): the room, the partition with its gap, floor and ceiling.  ``P``: :func:`params`."""
    mb = MeshBuilder()
    t = 0.15
    wall = M["wall_plaster"]
    for lo, hi in (((ROOM_X0 - t, ROOM_Y0 - t, 0.0), (ROOM_X1 + t, ROOM_Y0, ROOM_H)),
                   ((ROOM_X0 - t, ROOM_Y1, 0.0), (ROOM_X1 + t, ROOM_Y1 + t, ROOM_H)),
                   ((ROOM_X0 - t, ROOM_Y0, 0.0), (ROOM_X0, ROOM_Y1, ROOM_H)),
                   ((ROOM_X1, ROOM_Y0, 0.0), (ROOM_X1 + t, ROOM_Y1, ROOM_H))):
        mb.aabox(lo, hi, wall)
    x0, x1 = BARRIER_X, BARRIER_X + BARRIER_T
    g = GAP_WIDTH / 2
    mb.aabox((x0, ROOM_Y0, 0.0), (x1, -g, BARRIER_H), M["fabric_red"])
    mb.aabox((x0, g, 0.0), (x1, PART_Y1, BARRIER_H), M["fabric_blue"])
    # posts at the gap's edges and the partition's free end: the landmarks a camera sees
    for y in (-g - 0.1, g + 0.1, PART_Y1 - 0.1):
        mb.vcylinder(x0 + BARRIER_T / 2, y, 0.0, BARRIER_H + 0.3, 0.08, M["metal"], 16)
    mb.quad([(ROOM_X0, ROOM_Y0, 0.0), (ROOM_X1, ROOM_Y0, 0.0), (ROOM_X1, ROOM_Y1, 0.0), (ROOM_X0, ROOM_Y1, 0.0)],
            M["floor_tiles"])
    mb.quad([(ROOM_X0, ROOM_Y0, ROOM_H), (ROOM_X1, ROOM_Y0, ROOM_H), (ROOM_X1, ROOM_Y1, ROOM_H),
             (ROOM_X0, ROOM_Y1, ROOM_H)], M["ceiling"])
    V, F, mats = mb.arrays()
    route = make_route([("line", min(ROUTE_M + 1.0, ROOM_X1 - 0.8))])
    info = {"gap_width_m": GAP_WIDTH, "barrier_x_m": BARRIER_X, "round_width_m": ROUND_WIDTH,
            "partition_left_end_y_m": PART_Y1}
    return World(KIND, 0, 0, dict(P), V, F, mats, indoor=True, info=info), route


def passage(xy) -> dict:
    """Which way a driven path (T, 2) passed the partition: ``"gap"``, ``"round"`` (left of the
    partition's free end), ``"none"`` (never got past it); and where it crossed (y, m)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    mid = BARRIER_X + BARRIER_T / 2
    past = np.flatnonzero((xy[:-1, 0] < mid) & (xy[1:, 0] >= mid))
    if len(past) == 0:
        return {"way": "none", "y_m": None}
    i = int(past[0])
    a, b = xy[i], xy[i + 1]
    y = float(a[1] + (mid - a[0]) / max(b[0] - a[0], 1e-9) * (b[1] - a[1]))
    way = "gap" if abs(y) < GAP_WIDTH / 2 else ("round" if y > PART_Y1 else "through the partition")
    return {"way": way, "y_m": round(y, 3)}


#: BGR-free RGB colours of the overlaid paths, in order.
PATH_COLOURS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189), (140, 86, 75))


def draw_paths(paths: dict, node_xy=None, px_per_m: float = 50.0) -> "np.ndarray":
    """(H, W, 3) uint8 RGB bird's-eye view of the gap world (north = +y up): walls and the
    partition (grey / red / blue), the map's nodes (small dark blue dots), and each path of
    ``paths`` (label -> (T, 2) xy) in its own colour with a legend; the start of each path
    is a ring, its end a filled dot."""
    import cv2  # lazy: loads cv2

    lo = np.array([ROOM_X0 - 0.3, ROOM_Y0 - 0.3])
    hi = np.array([ROOM_X1 + 0.3, ROOM_Y1 + 0.3])
    legend_h = 22 * max(1, len(paths)) + 10
    W = int(np.ceil((hi - lo)[0] * px_per_m))
    H = int(np.ceil((hi - lo)[1] * px_per_m))
    img = np.full((H + legend_h, W, 3), 255, np.uint8)

    def px(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([(xy[:, 0] - lo[0]) * px_per_m, (hi[1] - xy[:, 1]) * px_per_m], 1).round().astype(np.int32)

    def rect(x0, y0, x1, y1, col):
        a, b = px([[x0, y1]])[0], px([[x1, y0]])[0]
        cv2.rectangle(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), col, -1)

    t = 0.15
    grey = (150, 150, 150)
    rect(ROOM_X0 - t, ROOM_Y0 - t, ROOM_X1 + t, ROOM_Y0, grey)
    rect(ROOM_X0 - t, ROOM_Y1, ROOM_X1 + t, ROOM_Y1 + t, grey)
    rect(ROOM_X0 - t, ROOM_Y0, ROOM_X0, ROOM_Y1, grey)
    rect(ROOM_X1, ROOM_Y0, ROOM_X1 + t, ROOM_Y1, grey)
    g = GAP_WIDTH / 2
    rect(BARRIER_X, ROOM_Y0, BARRIER_X + BARRIER_T, -g, (200, 70, 60))
    rect(BARRIER_X, g, BARRIER_X + BARRIER_T, PART_Y1, (60, 90, 180))
    if node_xy is not None:
        for q in px(node_xy):
            cv2.circle(img, (int(q[0]), int(q[1])), 3, (40, 60, 140), -1, cv2.LINE_AA)
    for i, (label, xy) in enumerate(paths.items()):
        col = PATH_COLOURS[i % len(PATH_COLOURS)]
        q = px(xy)
        cv2.polylines(img, [q], False, col, 2, cv2.LINE_AA)
        cv2.circle(img, (int(q[0, 0]), int(q[0, 1])), 6, col, 2, cv2.LINE_AA)
        cv2.circle(img, (int(q[-1, 0]), int(q[-1, 1])), 5, col, -1, cv2.LINE_AA)
        y = H + 18 + 22 * i
        cv2.line(img, (10, y - 5), (40, y - 5), col, 3)
        cv2.putText(img, str(label), (48, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img
