"""Pictures of a trial: a bird's-eye plot and a video of the camera beside the current subgoal.

Bird's-eye (PNG, north = +y up): the world's obstacle footprint in the robot's body band
(grey), the map's nodes and edges (blue), the novel obstacles (red), the driven path
coloured by time (cv2's viridis, dark = start), collisions (magenta crosses), the start
(green) and the goal with its arrival circle (orange).
"""

from __future__ import annotations

import numpy as np

from exaug.sim.collision import clip_to_slab


def _cv2():
    import cv2  # lazy: loads cv2

    return cv2


def birdseye(sw, topomap, log: dict, spec: dict, robot, goal_radius: float, px_per_m: float = 40.0,
             margin: float = 2.5) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    cv2 = _cv2()
    pose = np.asarray(log["pose"], np.float64)
    pts = np.concatenate([pose[:, :2], topomap.node_pose[:, :2]])
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    W, H = (int(np.ceil((hi - lo)[0] * px_per_m)) + 1, int(np.ceil((hi - lo)[1] * px_per_m)) + 1)
    scale = min(1.0, 1600 / max(W, H))
    s = px_per_m * scale
    W, H = int(W * scale) + 1, int(H * scale) + 1

    def px(xy):
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.stack([(xy[:, 0] - lo[0]) * s, (hi[1] - xy[:, 1]) * s], 1).round().astype(np.int32)

    img = np.full((H, W, 3), 255, np.uint8)
    # the obstacle footprint: every obstacle triangle's part in the body band above the ground there
    tris = sw.obstacle_triangles()
    inside = ((tris[..., 0].max(1) >= lo[0]) & (tris[..., 0].min(1) <= hi[0]) & (tris[..., 1].max(1) >= lo[1])
              & (tris[..., 1].min(1) <= hi[1]))
    tris = tris[inside]
    if len(tris):
        g = sw.ground_z(tris.mean(1)[:, :2])
        z0, z1 = robot.body_z
        rel = tris.copy()
        rel[..., 2] -= g[:, None]
        poly, n = clip_to_slab(rel, z0, z1)
        n_novel = 0 if sw.novel_index is None else len(sw.novel_index.tris)
        novel = np.zeros(len(sw.obstacle_triangles()), bool)
        if n_novel:
            novel[-n_novel:] = True
        novel = novel[inside]
        for k in np.flatnonzero(n > 0):
            q = px(poly[k, :n[k], :2])
            col = (220, 60, 60) if novel[k] else (150, 150, 150)
            if n[k] >= 3:
                cv2.fillPoly(img, [q], col)
            cv2.polylines(img, [q], True, col, 1)
    for ob in spec.get("obstacles", []):  # novel obstacles filled, whatever their height
        c = np.asarray(ob["xy"], np.float64)
        if ob["shape"] == "cylinder":
            q = px(c)[0]
            cv2.circle(img, (int(q[0]), int(q[1])), max(1, int(round(float(ob["radius"]) * s))), (220, 60, 60), -1)
        else:
            hx, hy = float(ob["size"][0]) / 2, float(ob["size"][1]) / 2
            a = float(ob.get("yaw", 0.0))
            R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]) @ R.T + c
            cv2.fillPoly(img, [px(corners)], (220, 60, 60))
    nodes = px(topomap.node_pose[:, :2])
    cv2.polylines(img, [nodes], False, (120, 160, 230), 1, cv2.LINE_AA)
    for q in nodes:
        cv2.circle(img, tuple(int(v) for v in q), 3, (40, 80, 200), -1, cv2.LINE_AA)
    gq = tuple(int(v) for v in nodes[-1])
    cv2.circle(img, gq, max(2, int(goal_radius * s)), (255, 150, 0), 2, cv2.LINE_AA)
    path = px(pose[:, :2])
    cmap = cv2.applyColorMap(np.linspace(0, 255, max(len(path), 2)).astype(np.uint8)[:, None], cv2.COLORMAP_VIRIDIS)
    for i in range(len(path) - 1):
        c = cmap[i, 0, ::-1]
        cv2.line(img, tuple(int(v) for v in path[i]), tuple(int(v) for v in path[i + 1]),
                 (int(c[0]), int(c[1]), int(c[2])), 2, cv2.LINE_AA)
    st = px(np.asarray(spec["start"])[:2])[0]
    cv2.circle(img, (int(st[0]), int(st[1])), max(2, int(robot.radius * s)), (0, 170, 0), 2, cv2.LINE_AA)
    for i, ev in enumerate(log["event"]):
        if ev:
            q = path[i + 1]
            cv2.drawMarker(img, (int(q[0]), int(q[1])), (230, 0, 230), cv2.MARKER_TILTED_CROSS, 14, 2)
    return img


def write_png(path, rgb: np.ndarray) -> None:
    _cv2().imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def write_video(path, frames: list, topomap, fps: float = 4.0, height: int = 160) -> int:
    """mp4 (OpenCV mp4v) of [camera view | current subgoal image] per frame; returns frames written."""
    cv2 = _cv2()
    if not frames:
        return 0

    def fit(im):
        h, w = im.shape[:2]
        return cv2.resize(np.ascontiguousarray(im), (max(1, int(round(w * height / h))), height),
                          interpolation=cv2.INTER_NEAREST)

    first = frames[0][0]
    goal_shape = topomap.images[0].shape
    blank = np.zeros(goal_shape, np.uint8)
    size = None
    vw = None
    n = 0
    for img, sg in frames:
        cam = fit(img if img is not None else np.zeros_like(first))
        goal = fit(topomap.images[int(sg)] if sg is not None else blank)
        frame = np.concatenate([cam, np.full((height, 4, 3), 255, np.uint8), goal], 1)
        if vw is None:
            size = (frame.shape[1] // 2 * 2, frame.shape[0] // 2 * 2)
            vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
        vw.write(np.ascontiguousarray(frame[: size[1], : size[0], ::-1]))
        n += 1
    vw.release()
    return n
