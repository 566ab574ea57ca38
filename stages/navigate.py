"""``exaug navigate``: closed-loop trials of a policy (or a built-in controller) in the simulator.

Two stages on the project's runner (partitions, atomic publish, resume after a kill):

* :class:`MapStage` (``navigate-maps``): one partition per environment; records the
  teleoperated topological map of each (:func:`exaug.evaluation.trials.record_map`)::

      OUT/maps/<env>/map.json, images/node_XXX.png

* :class:`NavigateStage` (``navigate``): one partition per trial (``<env>-t<k>``); runs
  the controller through the navigator in the simulator::

      OUT/<name>/trials/<env>-t<k>/trial.json   spec (start, obstacles), metrics, the driven log
                                  /birdseye.png  /video.mp4
      OUT/<name>/summary.json, summary.md         means per world kind and overall

Controllers: ``policy`` (a trained run folder, through :class:`exaug.navigation.Navigator`),
``replay`` (the map's recorded commands, open loop) and ``random``.

For a run manifest, :func:`closed_loop_stages` returns the stages of one robot/camera and
several policies sharing one set of maps.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, fields
from pathlib import Path

import click
import numpy as np

from exaug.evaluation.metrics import NEAR_CONTACT_M, summarise, trav_rates, trav_tracking
from exaug.evaluation.trials import (
    BUILTIN_CONTROLLERS,
    EnvSpec,
    NavigatorController,
    RandomController,
    ReplayController,
    Settings,
    build_env,
    environments,
    record_map,
    run_trial,
    trial_spec,
)
from exaug.navigation.navigator import (
    Conditioning,
    Navigator,
    NavSettings,
    conditioning_warnings,
    training_conditioning,
)
from exaug.navigation.topomap import TopoMap
from exaug.pipeline.cliutil import handle_errors
from exaug.pipeline.errors import StageError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import shipped_manifest
from exaug.pipeline.runner import Input, PartResult, Stage, run_stage
from exaug.sim.pictures import birdseye, write_png, write_video
from exaug.sim.robot import SimRobot
from exaug.sim.simulator import Simulator

BUILTIN = BUILTIN_CONTROLLERS  # replay, random: the harness's (evaluation.trials)


def _settings(d: dict):
    return Settings.from_json(d)


def _robot(d: dict):
    return SimRobot.from_json(d)


class MapStage(Stage):
    """config: {"robot": SimRobot.to_json(), "settings": Settings.to_json()}."""

    name = "navigate-maps"
    version = "1"

    def _envs(self):
        return environments(_settings(self.config["settings"]), _robot(self.config["robot"]))

    def partitions(self):
        return sorted(e.key for e in self._envs())

    def process(self, key, work):
        env = {e.key: e for e in self._envs()}[key]
        m = record_map(env, _robot(self.config["robot"]), _settings(self.config["settings"]))
        m.save(work / key)
        return PartResult(counts={"items_in": 1, "items_out": 1},
                          extra={"nodes": m.n_nodes, "path_length_m": round(m.path_length(), 3),
                                 "recording_collisions": m.source["recording_collisions"]})

    def finalize(self, results, parts, final):
        for key, d in parts.items():
            shutil.move(str(d / key), final / key)
        return {"maps": {k: r.extra for k, r in results.items()}}


class NavigateStage(Stage):
    """inputs: ``maps`` -> a MapStage output, ``policy`` -> a trained run folder or its model.pt
    (controller "policy"; a run folder when a TrainStage in the same plan produces it: the runner
    checks a produced input's own report).
    config: {"controller": "policy" | "replay" | "random", "robot", "settings",
    "conditioning": {radius, radius_trav, w_limit, dt} overrides, "nav": NavSettings fields}."""

    name = "navigate"
    version = "1"

    def _envs(self):
        return environments(_settings(self.config["settings"]), _robot(self.config["robot"]))

    def partitions(self):
        n = _settings(self.config["settings"]).trials
        return sorted(f"{e.key}-t{t}" for e in self._envs() for t in range(n))

    def controller(self, topomap, robot, settings, trial_seed: int):
        kind = self.config["controller"]
        if kind == "replay":
            return ReplayController(topomap), None
        if kind == "random":
            return RandomController(robot, trial_seed), None
        from exaug.navigation.trained_policy import TrainedPolicy  # lazy: loads cv2, torch

        src = Path(self.inputs["policy"].path)  # a run folder (a TrainStage's output) or its model.pt
        nav_settings = NavSettings(**(self.config.get("nav") or {}))
        pol = TrainedPolicy(src if src.is_dir() else src.parent, mask=nav_settings.input_mask)
        cond, self.cond_warnings = policy_conditioning(pol, robot.to_json(), self.config.get("conditioning"))
        nav = Navigator(pol, topomap, cond, nav_settings)
        return NavigatorController(nav), pol

    def process(self, key, work):
        env_key, t = key.rsplit("-t", 1)
        env = {e.key: e for e in self._envs()}[env_key]
        settings = _settings(self.config["settings"])
        robot = _robot(self.config["robot"])
        topomap = TopoMap.load(Path(self.inputs["maps"].path) / env_key)
        sw, _route, _params = build_env(env)
        spec = trial_spec(env, int(t), topomap, settings, sw, robot)
        ctl, pol = self.controller(topomap, robot, settings, hash_seed(settings.seed, env_key, int(t)))
        size = pol.input_size if pol is not None else None
        world = sw.with_obstacles(spec["obstacles"])
        sim = Simulator(world, robot, image_size=size, dt=settings.dt)
        t0 = time.perf_counter()
        res = run_trial(sim, ctl, topomap, spec, settings)
        wall = time.perf_counter() - t0
        d = work / key
        d.mkdir()
        log = {k: [list(v) if isinstance(v, tuple) else v for v in vals] for k, vals in res["log"].items()}
        doc = {"key": key, "controller": self.config["controller"], "spec": spec, "metrics": res["metrics"],
               "wall_s": round(wall, 3), "steps": len(log["cmd"]), "log": log,
               "policy": pol.describe() if pol is not None else None,
               "navigator": ctl.nav.describe() if hasattr(ctl, "nav") else None,
               "conditioning_warnings": list(getattr(self, "cond_warnings", []))}
        (d / "trial.json").write_text(json.dumps(doc, indent=1))
        write_png(d / "birdseye.png", birdseye(world, topomap, res["log"], spec, robot, settings.goal_radius))
        n_frames = write_video(d / "video.mp4", res["frames"], topomap, fps=1.0 / (settings.dt * max(1, settings.video_every)))
        m = res["metrics"]

        trav = trav_tracking(log["t1"], log["clearance"], robot.radius,
                             ctl.nav.settings.trav_threshold if hasattr(ctl, "nav") else 0.5)
        return PartResult(counts={"items_in": 1, "items_out": 1, "steps": len(log["cmd"]), "video_frames": n_frames},
                          extra={**{k: m[k] for k in ("GA", "CF", "TC", "SPL", "collisions", "time_s",
                                                      "path_length_m", "end")}, "wall_s": round(wall, 3),
                                 "kind": env.kind, "novel": env.novel,
                                 "localisation": ctl.nav.settings.localisation if hasattr(ctl, "nav") else None,
                                 "input_mask": None if pol is None else pol.mask is not None, **trav})

    def finalize(self, results, parts, final):
        (final / "trials").mkdir()
        for key, d in parts.items():
            shutil.move(str(d / key), final / "trials" / key)
        rows = {k: r.extra for k, r in results.items()}
        summary = summarise_rows(rows)
        (final / "summary.json").write_text(json.dumps({"trials": rows, "summary": summary}, indent=1))
        (final / "summary.md").write_text(summary_table({self.label: summary}) + "\n" + trav_line(summary["all"]))
        return {"summary": summary}


def policy_conditioning(pol, robot: dict, over: dict | None) -> tuple:
    """(Conditioning, warnings) for a trained policy on ``robot`` (SimRobot.to_json()).

    ``over``: the manifest's {radius, radius_trav, w_limit, dt} overrides.  Without a dt, v_max
    and dt come from the run's training record (navigator.training_conditioning) so the reach
    input is one the policy saw; a run without one gets dt = 0.5 s and the robot's v_max.
    Every input outside the recorded training range gets a warning naming it (logged, and kept
    in trial.json's ``conditioning_warnings``)."""
    c = dict(over or {})
    trained = getattr(pol, "trained", None)
    mode = getattr(pol, "cond_mode", "scales")
    if c.get("dt") is None and trained:
        cond = training_conditioning(trained, robot, c.get("radius"), c.get("radius_trav"), c.get("w_limit"), mode)
    else:
        cond = Conditioning.of_robot(robot, float(c.get("dt") or LEGACY_DT), c.get("radius"), c.get("radius_trav"),
                                     c.get("w_limit"))
    msgs = [f"{getattr(pol, 'run_dir', 'the policy')}: {m}" for m in conditioning_warnings(cond, trained, mode)]
    for m in msgs:
        warnings.warn(m, stacklevel=2)
    return cond, msgs


#: The policy's step time [s] for a run folder that records no training conditioning.
LEGACY_DT = 0.5


def hash_seed(seed: int, env_key: str, trial: int) -> int:
    return int(seed) * 1_000_003 + sum(ord(c) * (i + 1) for i, c in enumerate(env_key)) * 101 + int(trial)


def summarise_rows(rows: dict) -> dict:
    """Means per world kind, per obstacle condition and overall."""
    def group(rs: list) -> dict:
        m = summarise(rs)
        if rs and any(r.get("near_steps") is not None for r in rs):
            m.update(trav_rates(rs))  # how well t_1 tracks contact (evaluation.metrics.trav_tracking)
        return m

    out = {"all": group(list(rows.values()))}
    for kind in sorted({r["kind"] for r in rows.values()}):
        out[kind] = group([r for r in rows.values() if r["kind"] == kind])
    out["novel_obstacles"] = group([r for r in rows.values() if r["novel"]])
    out["no_obstacles"] = group([r for r in rows.values() if not r["novel"]])
    # which navigator drove the rows (one trial set has one): the tables say it
    for key in ("localisation", "input_mask"):
        vals = {r.get(key) for r in rows.values()}
        if len(vals) == 1 and None not in vals:
            for m in out.values():
                m[key] = next(iter(vals))
    return out


def trav_line(m: dict) -> str:
    """One line on how well t_1 tracked contact over a trial set ("" without a traversability head)."""
    if m.get("t1_fires_near") is None and m.get("t1_clear_free") is None:
        return ""

    def pct(x):
        return "–" if x is None else f"{100 * x:.0f} %"

    return (f"\nTraversability: t_1 said blocked on {pct(m['t1_fires_near'])} of {m['near_steps']} steps in contact "
            f"or within {NEAR_CONTACT_M} m of it, and free on {pct(m['t1_clear_free'])} of {m['free_steps']} other steps.\n")


def summary_table(summaries: dict[str, dict]) -> str:
    """Markdown: one row per (method, group) with GA / CF / TC / SPL, time, path, trials."""
    lines = ["| method | localisation | mask | worlds | trials | GA | CF | TC | SPL | time (s) | path (m) | collisions |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in summaries.items():
        for group, m in s.items():
            if not m.get("trials"):
                continue
            loc = m.get("localisation") or "–"
            mask = {True: "on", False: "off"}.get(m.get("input_mask"), "–")
            lines.append(f"| {name} | {loc} | {mask} | {group} | {m['trials']} | {m['GA']:.2f} | {m['CF']:.2f} | "
                         f"{m['TC']:.2f} | "
                         f"{m['SPL']:.2f} | {m['time_s']:.1f} | {m['path_length_m']:.1f} | {m['collisions']} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- building the stages


def split_nav_settings(settings: dict | None) -> tuple[dict, dict]:
    """A closed-loop manifest's ``settings`` split into (evaluation.trials.Settings fields, NavSettings
    fields): ``localisation``, ``confirm_steps``, ``input_mask``, ``n_t``, ... sit beside the
    world and trial settings in the manifest."""
    keys = {f.name for f in fields(NavSettings)}
    d = dict(settings or {})
    return {k: v for k, v in d.items() if k not in keys}, {k: v for k, v in d.items() if k in keys}


def resolved_nav(nav: dict) -> dict:
    """Every NavSettings field with its value (defaults filled in): a trial set's config, and
    so its fingerprint, names the navigator that drove it; a bad value is a ValueError."""
    return asdict(NavSettings(**nav))


def closed_loop_stages(out_dir, policies: dict, robot, camera, settings: dict | None = None,
                       conditioning: dict | None = None, nav: dict | None = None,
                       baselines=BUILTIN, conditions: dict | None = None, tag: str | None = None) -> list[Stage]:
    """The stages of one closed-loop experiment: the maps of ``robot`` + ``camera`` (manifest
    paths or dicts) and one NavigateStage per policy (``name -> Input`` of a trained run folder,
    e.g. ``Input(train_stage.out, producer=train_stage)``) and per built-in baseline.

    ``settings``: :class:`exaug.evaluation.trials.Settings` fields; ``conditioning``: r_s etc.
    overrides (radius, radius_trav, w_limit, dt); ``conditions``: per policy name, overrides of
    ``conditioning`` (Fig. 5: one policy under several r_s); ``nav``: NavSettings fields;
    ``tag``: the labels' prefix (default ``out_dir``'s name).  Outputs: ``out_dir/maps`` and
    ``out_dir/<name>``.
    """
    out_dir = Path(out_dir)
    r = SimRobot.from_manifests(robot, camera)
    settings, nav_in = split_nav_settings(settings)
    nav = resolved_nav({**nav_in, **(nav or {})})
    st = Settings.from_json(settings)
    cfg = {"robot": r.to_json(), "settings": st.to_json()}
    tag = tag or out_dir.name
    maps = MapStage(out_dir / "maps", config=cfg, label=f"navigate-maps:{tag}")
    stages: list[Stage] = [maps]
    for name in baselines:
        stages.append(NavigateStage(out_dir / name, inputs={"maps": Input(maps.out, producer=maps)},
                                    config=dict(cfg, controller=name), label=f"navigate:{tag}/{name}"))
    for name, inp in policies.items():
        cond = dict(conditioning or {}, **((conditions or {}).get(name) or {}))
        stages.append(NavigateStage(out_dir / name, inputs={"maps": Input(maps.out, producer=maps), "policy": inp},
                                    config=dict(cfg, controller="policy", conditioning=cond, nav=nav),
                                    label=f"navigate:{tag}/{name}"))
    return stages


# ----------------------------------------------------------------------------- CLI


@click.command("navigate")
@click.option("--policy", "policies", multiple=True, type=click.Path(file_okay=False, exists=True),
              help="A trained run folder (model.pt); repeat for several.")
@click.option("--controller", "controllers", multiple=True, type=click.Choice(BUILTIN),
              help="A built-in controller: replay (the map's commands, open loop) or random.")
@click.option("--robot", required=True, type=click.Path(dir_okay=False, exists=True), help="Robot manifest.")
@click.option("--camera", required=True, type=click.Path(dir_okay=False, exists=True), help="Camera manifest.")
@click.option("--worlds", default="gs,recon", show_default=True, help="World kinds: gs (indoor), recon (outdoor).")
@click.option("--envs", default=2, show_default=True, help="Environments per world kind (odd ones get obstacles).")
@click.option("--trials", default=3, show_default=True, help="Trials per environment.")
@click.option("--seed", default=0, show_default=True, help="Worlds are synth seed 1000 + seed.")
@click.option("--radius", type=float, default=None, help="r_s the policy is conditioned on (default: the robot's).")
@click.option("--radius-trav", type=float, default=None, help="r_s' of the traversability head (default r_s).")
@click.option("--w-limit", type=float, default=None, help="ω_l (default: the robot's w_max).")
@click.option("--dt", type=float, default=None,
              help="The policy's step time (s); default: from the run's training record, so the reach input "
                   "v_max·dt·N_s is one it trained on (0.5 s for a run folder without one).")
@click.option("--localisation", type=click.Choice(("paper", "confirmed", "next")), default="confirmed", show_default=True,
              help="paper: Algorithm 1's farthest passing node; confirmed: one node per step, farther only "
                   "after two consecutive passes; next: only the next node.")
@click.option("--mask/--no-mask", "input_mask", default=True, show_default=True,
              help="Multiply the images by the run's training coverage mask (mask.png).")
@click.option("--backoff", type=float, default=0.0, show_default=True,
              help="Beyond the paper: reverse at this speed (m/s) while t_1 <= 0.1 (the policy judges the robot "
                   "in contact); 0 = the paper's pivot only.")
@click.option("--safety-steps", type=int, default=1, show_default=True,
              help="Beyond the paper: the safety module reads the least traversability of the first N "
                   "waypoints; 1 = the paper's t_1.")
@click.option("--route-m", type=float, default=None,
              help="Route length (m) of every world (default: 10 indoor, 20 outdoor).")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--workers", default=1, show_default=True, help="Parallel trials.")
@handle_errors
def navigate_cmd(policies, controllers, robot, camera, worlds, envs, trials, seed, radius, radius_trav, w_limit,
                 dt, localisation, input_mask, backoff, safety_steps, route_m, out, workers):
    """Closed-loop trials: per-trial JSON, bird's-eye PNG and video, and a summary table."""
    if not policies and not controllers:
        raise click.UsageError("give --policy RUN_DIR and/or --controller replay|random")
    kinds = tuple(k.strip() for k in worlds.split(",") if k.strip())
    bad = [k for k in kinds if k not in ("gs", "recon")]
    if bad:
        raise click.UsageError(f"--worlds: unknown kind {bad[0]!r}; expected gs, recon")
    pol_inputs = {}
    for p in policies:
        # results are filed under the folder's name: a clash would replace another method's
        label = Path(p).resolve().name
        if label in BUILTIN or label in pol_inputs:
            what = f"the built-in {label} controller" if label in BUILTIN else "another --policy folder's"
            raise click.UsageError(f"--policy {p}: its results would be filed as {label!r}, replacing {what} "
                                   "results; give the run folder another name")
        f = Path(p) / "model.pt"
        if not f.is_file():
            raise StageError(f"{p}: no model.pt (a finished exaug train run folder)")
        pol_inputs[label] = Input(f)
    settings = {"kinds": list(kinds), "envs_per_kind": int(envs), "trials": int(trials), "seed": int(seed)}
    if route_m is not None:
        settings["route_m"] = {"gs": float(route_m), "recon": float(route_m)}
    cond = {"radius": radius, "radius_trav": radius_trav, "w_limit": w_limit, "dt": dt}
    if backoff < 0:
        raise click.UsageError(f"--backoff: a speed >= 0 m/s, got {backoff}")
    if safety_steps < 1:
        raise click.UsageError(f"--safety-steps: an integer >= 1, got {safety_steps}")
    nav = {"localisation": localisation, "input_mask": bool(input_mask), "backoff": float(backoff),
           "safety_steps": int(safety_steps)}
    stages = closed_loop_stages(out, pol_inputs, robot, camera, settings, cond, nav=nav, baselines=tuple(controllers))
    ex = make_executor(int(workers))
    summaries = {}
    for st in stages:
        o = run_stage(st, ex)
        click.echo(f"{st.label}: {o.status} ({o.seconds:.1f} s)", err=True)
        if isinstance(st, NavigateStage):
            summaries[st.out.name] = o.report["summary"]
    click.echo(summary_table(summaries), file=sys.stdout)
    for name, summ in summaries.items():
        line = trav_line(summ.get("all", {})).strip()
        if line:
            click.echo(f"{name}: {line}", file=sys.stdout)
    click.echo(f"trials, pictures and videos under {Path(out)}/<method>/trials/", err=True)


# ----------------------------------------------------------------------------- bench


def bench() -> dict:
    """Closed-loop step rate (render + policy + navigator + simulator step) with an untrained
    policy of the default size at 128x128, and the wall time of one replay trial."""
    import torch  # lazy: loads torch

    from exaug.navigation.trained_policy import TrainedPolicy  # lazy: loads cv2, torch
    from exaug.trainer.policy import Policy  # lazy: loads torch

    robot = SimRobot.from_manifests(shipped_manifest("robots", "vizbot.yaml"), shipped_manifest("cameras", "vizbot_cam.yaml"))
    st = Settings(kinds=("gs",), envs_per_kind=1, video_every=0)
    env = EnvSpec("gs", 0, 1000, 83, max(0.18, robot.radius), False)
    topomap = record_map(env, robot, st)
    sw, _r, _p = build_env(env)
    with tempfile.TemporaryDirectory() as tmp:
        model = Policy(n_steps=8, cond="scales")
        torch.save({"config": {"variant": "full"}, "policy_config": model.config, "model": model.state_dict(),
                    "step": 0, "input_size": [128, 128]}, Path(tmp) / "model.pt")
        pol = TrainedPolicy(tmp)
    sim = Simulator(sw, robot, image_size=(128, 128), dt=st.dt)
    nav = Navigator(pol, topomap, Conditioning.of_robot(robot.to_json(), 0.5))
    sim.reset(tuple(topomap.node_pose[0]))
    times: dict[str, list[float]] = {"render": [], "policy_nav": [], "sim_step": []}
    for _ in range(30):
        a = time.perf_counter()
        img = sim.observe()
        b = time.perf_counter()
        v, w, _info = nav.step(img)
        c = time.perf_counter()
        sim.step(v, w)
        d = time.perf_counter()
        times["render"].append(b - a)
        times["policy_nav"].append(c - b)
        times["sim_step"].append(d - c)
    med = {k: float(np.median(v[3:])) for k, v in times.items()}
    total = sum(med.values())
    a = time.perf_counter()
    res = run_trial(Simulator(sw, robot, dt=st.dt), ReplayController(topomap), topomap,
                    {"start": list(topomap.node_pose[0]), "obstacles": []}, st)
    replay_s = time.perf_counter() - a
    return {"closed_loop_steps_per_s": round(1.0 / total, 2), "render_ms": round(1e3 * med["render"], 2),
            "policy_navigator_ms": round(1e3 * med["policy_nav"], 2), "sim_step_ms": round(1e3 * med["sim_step"], 2),
            "replay_trial_s": round(replay_s, 2), "replay_trial_steps": len(res["log"]["cmd"]),
            "replay_trial_sim_s": round(res["metrics"]["time_s"], 1)}
