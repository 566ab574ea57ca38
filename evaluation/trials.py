"""Environments, map recording, trials and the trial loop of the closed-loop evaluation.

* **Environments**: worlds of the synth generators (``gs`` indoor, ``recon`` outdoor) with
  world seeds ``SIM_SEED_BASE + seed``: every training world of exaug (the demo's seed 0,
  depth-train's seed 1) is a different seed, so none is seen in training.  Obstacles are
  placed by the generator at least ``world_radius`` (+ margin) from its route.
* **Maps**: the route the generator built the world around, teleoperated in the simulator by
  a pure-pursuit operator at the robot's own speed (min of the world's nominal speed and
  0.9 v_max), a node image every ``node_period`` s, as the paper records its maps.
* **Trials**: ``trials`` per environment; trial ``t`` of environment ``e`` is a pure function
  of (seed, e, t): a start at the map's start (t = 0) or near it (t > 0), and in every second environment (odd e)
  novel obstacles on or between subgoal positions (placed after the map was recorded),
  plus optional off-path clutter (``clutter_per_10m``, the obstacle-density knob).
* **Trial loop** (:func:`run_trial`): render, controller, simulator step; ends at the goal
  (navigator done or within ``goal_radius``), at the time limit, or when stuck.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from exaug.evaluation import methods
from exaug.evaluation.metrics import trial_metrics
from exaug.navigation.topomap import TopoMap, from_recording
from exaug.sim import gapworld
from exaug.sim.obstacles import NOVEL_MATERIALS, SimWorld, obstacle_footprint_radius
from exaug.sim.robot import SimRobot
from exaug.sim.simulator import Simulator
from exaug.synth.generators import KIND_DEFAULTS, build_world, world_params

SIM_SEED_BASE = 1000
KINDS = ("gs", "recon")  # and "gap", the Fig. 5 world (exaug.sim.gapworld), when asked for


@dataclass(frozen=True)
class Settings:
    """Everything a closed-loop evaluation is a function of (besides robot and policy)."""

    kinds: tuple = KINDS
    envs_per_kind: int = 2
    trials: int = 3
    seed: int = 0
    route_m: dict = field(default_factory=lambda: {"gs": 10.0, "recon": 20.0})
    dt: float = 0.25  # control period, s
    node_period: float = 2.0  # s
    goal_radius: float = 0.5  # m
    obstacles: tuple = (1, 2)  # novel obstacles per trial in obstacle environments
    clutter_per_10m: float = 0.0  # off-path extra obstacles per 10 m of route, every environment
    # obstacles per 10 m placed by the world generator itself beside the route, closer than the
    # generator's own clearance (synth.generators.world_params clutter): geometry the policy must respect
    world_clutter: float = 0.0
    start_jitter: tuple = (0.15, 0.25)  # m, rad
    time_factor: float = 3.0  # time limit = factor * the map's duration + 10 s
    stuck_s: float = 15.0
    stuck_m: float = 0.15
    video_every: int = 2  # steps per video frame (0: no video)

    def to_json(self) -> dict:
        d = asdict(self)
        if not d["world_clutter"]:
            del d["world_clutter"]  # the settings (and fingerprints) of a run without the knob
        d["kinds"], d["obstacles"], d["start_jitter"] = list(self.kinds), list(self.obstacles), list(self.start_jitter)
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Settings":
        d = dict(d)
        for k in ("kinds", "obstacles", "start_jitter"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


@dataclass(frozen=True)
class EnvSpec:
    kind: str
    index: int  # within the kind
    world_seed: int
    frames: int
    world_radius: float
    novel: bool
    clutter: float = 0.0  # the generator's obstacles per 10 m beside the route (Settings.world_clutter)

    @property
    def key(self) -> str:
        return f"{self.kind}-{self.index:02d}"


def environments(settings: Settings, robot: SimRobot) -> list[EnvSpec]:
    """The evaluation environments; the world's generator clearance is at least the robot's radius."""
    out = []
    for kind in settings.kinds:
        d = gapworld.DEFAULTS if kind == gapworld.KIND else KIND_DEFAULTS[kind]
        route_m = settings.route_m.get(kind, gapworld.ROUTE_M if kind == gapworld.KIND else None)
        frames = max(8, int(round(route_m / d["v_nom"] * d["rate"])))
        for e in range(settings.envs_per_kind):
            out.append(EnvSpec(kind, e, SIM_SEED_BASE + settings.seed, frames,
                               max(float(d["radius"]), robot.radius), e % 2 == 1,
                               0.0 if kind == gapworld.KIND else float(settings.world_clutter)))
    return out


def build_env(env: EnvSpec):
    """(SimWorld without novel obstacles, the generator's route)."""
    if env.kind == gapworld.KIND:  # the Fig. 5 world: one fixed layout, whatever the seed
        params = gapworld.params(env.frames)
        world, route = gapworld.build_gap_world(params)
        return SimWorld(world), route, params
    params = world_params(env.kind, env.frames, {"radius": env.world_radius}, clutter=env.clutter)
    world, route = build_world(env.kind, env.world_seed, env.index, params)
    return SimWorld(world), route, params


# ----------------------------------------------------------------------------- maps


def teleop_drive(sim: Simulator, route, params: dict, v_nom: float) -> dict:
    """Drive ``route`` in ``sim`` with a pure-pursuit operator; returns the recording
    {time (T,), pose (T, 3), cmd (T, 2), collisions}.  Ends where the generator's own drive
    ends (the route continues a few metres beyond it)."""
    r = sim.robot
    D = params["frames"] / params["rate"] * params["v_nom"]
    look = float(params["lookahead"])
    sim.reset((0.0, 0.0, 0.0))
    T, P, C = [0.0], [sim.pose], []
    i_near = 0
    N = len(route.s)
    for _ in range(int(4 * D / max(v_nom, 1e-3) / sim.dt) + 10):
        x, y, yaw = sim.pose
        j1 = min(N, i_near + 400)
        i_near += int(np.argmin((route.xy[i_near:j1, 0] - x) ** 2 + (route.xy[i_near:j1, 1] - y) ** 2))
        if route.s[i_near] >= D:
            break
        it = min(N - 1, int(np.searchsorted(route.s, route.s[i_near] + look)))
        ia = min(N - 1, int(np.searchsorted(route.s, route.s[i_near] + 2 * look)))
        kmax = float(np.abs(route.curvature[i_near:ia + 1]).max())
        v = v_nom if kmax < 1e-6 else min(v_nom, math.sqrt(float(params["a_lat"]) / kmax), 0.85 * r.w_max / kmax)
        alpha = math.atan2(route.xy[it, 1] - y, route.xy[it, 0] - x) - yaw
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        ld = math.hypot(route.xy[it, 0] - x, route.xy[it, 1] - y)
        w = float(np.clip(2.0 * max(v, 0.05) * math.sin(alpha) / max(ld, 1e-3), -r.w_max, r.w_max))
        if abs(alpha) > 1.0:  # far off heading: turn first (never happens on the route)
            v = 0.0
        res = sim.step(v, w)
        C.append((res.v, res.w))
        T.append(sim.t)
        P.append(sim.pose)
    C.append((0.0, 0.0))
    return {"time": np.array(T), "pose": np.array(P), "cmd": np.array(C), "collisions": sim.collisions}


def record_map(env: EnvSpec, robot: SimRobot, settings: Settings, image_size=None) -> TopoMap:
    """The teleoperated map of an environment, before any novel obstacle is placed."""
    sw, route, params = build_env(env)
    sim = Simulator(sw, robot, image_size=image_size, dt=settings.dt)
    v_nom = min(float(params["v_nom"]), 0.9 * robot.v_max)
    rec = teleop_drive(sim, route, params, v_nom)
    cam = sim.camera.to_manifest()
    env_json = {k: v for k, v in asdict(env).items() if k != "clutter" or v}  # as before the knob when 0
    source = {"kind": "sim", "env": env_json, "world_params": params, "v_nom": v_nom,
              "recording_collisions": int(rec["collisions"]), "dt": settings.dt}
    return from_recording(lambda i: sim.observe(tuple(rec["pose"][i])), rec["time"], rec["pose"], rec["cmd"],
                          robot.to_json(), cam, settings.node_period, source)


# ----------------------------------------------------------------------------- trials


def _rng(*key) -> np.random.Generator:
    return np.random.default_rng([int(k) for k in key])


def _random_obstacle(rng, xy, kind: str) -> dict:
    mat = NOVEL_MATERIALS[int(rng.integers(0, len(NOVEL_MATERIALS)))]
    if rng.random() < 0.5:
        s = 1.0 if kind == "gs" else 1.5
        return {"shape": "box", "xy": [float(xy[0]), float(xy[1])],
                "size": [float(rng.uniform(0.25, 0.5) * s), float(rng.uniform(0.25, 0.5) * s), float(rng.uniform(0.4, 1.0))],
                "yaw": float(rng.uniform(-math.pi, math.pi)), "material": mat}
    return {"shape": "cylinder", "xy": [float(xy[0]), float(xy[1])], "radius": float(rng.uniform(0.12, 0.25)),
            "height": float(rng.uniform(0.5, 1.1)), "material": mat}


def trial_spec(env: EnvSpec, trial: int, topomap: TopoMap, settings: Settings, sw: SimWorld,
               robot: SimRobot) -> dict:
    """Start pose and novel obstacles of trial ``trial``: a pure function of (seed, env, trial)
    (and the map and world they are placed in)."""
    rng = _rng(settings.seed, 7, ord(env.kind[0]), env.index, trial)
    nodes = topomap.node_pose
    obstacles: list[dict] = []
    if env.novel and len(nodes) >= 4:
        n_ob = int(rng.integers(settings.obstacles[0], settings.obstacles[1] + 1))
        for _ in range(n_ob):
            for _try in range(30):
                # on a subgoal or half-way to the next, never at the first two nodes or the goal
                k = int(rng.integers(2, len(nodes) - 1))
                frac = 0.5 if rng.random() < 0.5 else 0.0
                p = nodes[k, :2] + frac * (nodes[min(k + 1, len(nodes) - 1), :2] - nodes[k, :2])
                yaw = nodes[k, 2]
                p = p + rng.uniform(-0.25, 0.25) * np.array([-math.sin(yaw), math.cos(yaw)])
                ob = _random_obstacle(rng, p, env.kind)
                if _fits(sw, ob, obstacles, nodes, robot):
                    obstacles.append(ob)
                    break
    L = topomap.path_length()
    for _ in range(int(round(settings.clutter_per_10m * L / 10.0))):
        for _try in range(30):
            k = int(rng.integers(1, len(nodes)))
            yaw = nodes[k, 2]
            side = 1.0 if rng.random() < 0.5 else -1.0
            off = side * (robot.radius + rng.uniform(0.35, 1.2))
            p = nodes[k, :2] + off * np.array([-math.sin(yaw), math.cos(yaw)])
            ob = _random_obstacle(rng, p, env.kind)
            if _fits(sw, ob, obstacles, nodes, robot, keep_path=True):
                obstacles.append(ob)
                break
    start = nodes[0].copy()
    placed = sw.with_obstacles(obstacles)
    # trial 0 starts where the map starts (open-loop replay must then retrace the map);
    # the others around it, as the paper places its robot
    for _try in range(30 if trial > 0 else 0):
        j = rng.uniform(-1, 1, 3) * np.array([settings.start_jitter[0], settings.start_jitter[0],
                                               settings.start_jitter[1]])
        cand = start + j
        if body_clearance(placed, cand[0], cand[1], robot) >= robot.radius:
            start = cand
            break
    return {"env": env.key, "trial": int(trial), "start": [float(v) for v in start], "obstacles": obstacles}


def _fits(sw: SimWorld, ob: dict, placed: list, nodes, robot: SimRobot, keep_path: bool = False) -> bool:
    """An obstacle may stand where the world is free around it, away from the start, the goal
    and the other novel obstacles (and, for clutter, off the robot's path)."""
    p = np.asarray(ob["xy"], np.float64)
    fr = obstacle_footprint_radius(ob)
    g = float(sw.ground_z(p))
    if sw.clearance(p[0], p[1], g + 0.02, g + 1.0, fr + 0.6) < fr + 0.05:
        return False
    d_nodes = np.linalg.norm(nodes[:, :2] - p, axis=1)
    if min(d_nodes[0], d_nodes[-1]) < fr + robot.radius + 0.6:
        return False
    if keep_path and d_nodes.min() < fr + robot.radius + 0.3:
        return False
    return all(np.linalg.norm(np.asarray(o["xy"]) - p) > fr + obstacle_footprint_radius(o) + 0.2 for o in placed)


def body_clearance(sw: SimWorld, x: float, y: float, robot: SimRobot) -> float:
    """The robot body's horizontal clearance (m) at (x, y) (inf beyond radius + 0.5 m)."""
    g = float(sw.ground_z(np.array([x, y])))
    return sw.clearance(x, y, g + robot.body_z[0], g + robot.body_z[1], robot.radius + 0.5)


# ----------------------------------------------------------------------------- controllers

#: The controllers a closed loop runs without a trained policy: exaug.evaluation.methods.
BUILTIN_CONTROLLERS = methods.BUILTIN_CONTROLLERS


class NavigatorController:
    """The navigator (Algorithm 1) around a policy: needs the camera image each step."""

    needs_image = True

    def __init__(self, navigator):
        self.nav = navigator

    def reset(self):
        self.nav.reset()

    def step(self, image):
        return self.nav.step(image)


class ReplayController:
    """Open-loop replay of the map's recorded commands, one per control period."""

    needs_image = False

    def __init__(self, topomap: TopoMap):
        self.cmd = np.asarray(topomap.record["cmd"], np.float64)

    def reset(self):
        self.k = 0

    def step(self, image):
        if self.k >= len(self.cmd):
            return 0.0, 0.0, {"done": True, "n_c": None}
        v, w = self.cmd[self.k]
        self.k += 1
        return float(v), float(w), {"done": self.k >= len(self.cmd), "n_c": None}


class RandomController:
    """v ~ U[0, v_max], ω ~ U[-ω_max, ω_max] each step (seeded)."""

    needs_image = False

    def __init__(self, robot: SimRobot, seed: int):
        self.robot, self.seed = robot, int(seed)

    def reset(self):
        self.rng = _rng(self.seed, 11)

    def step(self, image):
        u = self.rng.random(2)
        return float(u[0] * self.robot.v_max), float((2 * u[1] - 1) * self.robot.w_max), {"done": False, "n_c": None}


# ----------------------------------------------------------------------------- the loop


def run_trial(sim: Simulator, controller, topomap: TopoMap, spec: dict, settings: Settings,
              subgoal_image=None) -> dict:
    """Run one trial.  Returns {"metrics", "log": {time, pose, cmd, n_c, blocked, event, pivot, t1, clearance},
    "frames": [(camera view, subgoal index)] every ``video_every`` steps}."""
    sim.reset(spec["start"])
    controller.reset()
    duration = float(topomap.node_time[-1] - topomap.node_time[0])
    t_limit = settings.time_factor * duration + 10.0
    goal = topomap.node_pose[-1, :2]
    log = {"time": [0.0], "pose": [sim.pose], "cmd": [], "n_c": [], "blocked": [], "event": [], "pivot": [],
           "t1": [], "clearance": []}
    frames = []
    end = "time_limit"
    win = max(1, int(round(settings.stuck_s / sim.dt)))
    k = 0
    while sim.t < t_limit - 1e-9:
        want_frame = settings.video_every > 0 and k % settings.video_every == 0
        img = sim.observe() if (controller.needs_image or want_frame) else None
        v, w, info = controller.step(img)
        if want_frame:
            sg = info.get("subgoal")
            if sg is None:  # a controller without a map position: the node after the nearest one
                d = np.linalg.norm(topomap.node_pose[:, :2] - np.asarray(sim.pose[:2]), axis=1)
                sg = min(int(np.argmin(d)) + 1, topomap.n_nodes - 1)
            frames.append((img, sg))
        if info.get("done"):
            end = "done"
            break
        res = sim.step(v, w)
        log["time"].append(sim.t)
        log["pose"].append(sim.pose)
        log["cmd"].append((res.v, res.w))
        log["n_c"].append(info.get("n_c"))
        log["blocked"].append(res.blocked)
        log["event"].append(res.event)
        log["pivot"].append(bool(info.get("pivot", False)))
        # t_1 the safety module judged this step by (None: no traversability head), and the body's
        # clearance after it (m; None beyond the query's reach): how well t_1 tracks contact
        log["t1"].append(None if info.get("t1") is None else float(info["t1"]))
        log["clearance"].append(float(res.clearance) if math.isfinite(res.clearance) else None)
        k += 1
        if math.hypot(sim.x - goal[0], sim.y - goal[1]) < settings.goal_radius:
            end = "goal"
            break
        if len(log["pose"]) > win:
            a, b = np.asarray(log["pose"][-win - 1][:2]), np.asarray(sim.pose[:2])
            if np.linalg.norm(a - b) < settings.stuck_m:
                end = "stuck"
                break
    pose = np.asarray(log["pose"])
    ref = topomap.path_length() + float(np.linalg.norm(np.asarray(spec["start"][:2]) - topomap.node_pose[0, :2]))
    m = trial_metrics(pose[:, :2], np.asarray(log["time"]), sim.collisions, topomap.node_pose[:, :2],
                      settings.goal_radius, ref, end)
    return {"metrics": m, "log": log, "frames": frames}
