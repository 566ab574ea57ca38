"""The named closed-loop experiments of a run manifest (``experiments.closed_loops``: Table I[b],
Table II, Fig. 5, new robots) as stages: per experiment and (robot, camera) pair its maps and one
trial set per method and training seed, then one
:class:`~exaug.stages.closed_loop.ClosedLoopTablesStage` (what its tables say:
:mod:`exaug.stages.closed_loop`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

from exaug.evaluation.trials import Settings
from exaug.pipeline.manifests import ManifestError
from exaug.pipeline.runner import Input, Stage
from exaug.sim import gapworld
from exaug.sim.robot import SimRobot
from exaug.stages.closed_loop import ClosedLoopTablesStage
from exaug.stages.navigate import (
    MapStage,
    NavigateStage,
    closed_loop_stages,
    resolved_nav,
    split_nav_settings,
)


def seed_name(name: str, k: int) -> str:
    """The TrainStage name of training seed ``k`` of policy ``name``: seed 0 keeps the name (a run
    of one seed is unchanged), seed k > 0 trains with params.train.seed + k into ``name.s<k>``."""
    return name if k == 0 else f"{name}.s{k}"


def policy_name(spec: dict) -> str:
    """The TrainStage name of a policy spec (the naming Table I[a] uses, so runs share policies)."""
    return spec["variant"] if spec["camera"] is None else f"{spec['variant']}-{spec['camera']}"


def named_closed_loops_stages(cls: dict, out: Path, policy: Callable[..., list[Stage]], target_cameras: list[dict],
                              run_file=None) -> list[Stage]:
    """The stages of ``experiments.closed_loops`` (validated by experiments.schemas.load_closed_loops):
    per experiment and pair, closed_loop_stages(); then one :class:`ClosedLoopTablesStage`.

    ``policy(spec[, train])`` returns the TrainStages of a policy spec ({variant, camera}), one per
    training seed (seed 0 first), adding them to the run's plan once; with the experiment's
    ``train`` ({steps, datasets}) the policy trained for the closed loop (``<name>-closed-loop``).  Each seed gets its own
    trial set: method ``m``'s seed 0 drives into ``<pair>/m`` (a one-seed run's folders are
    unchanged), seed k into ``<pair>/m.s<k>``; the tables config lists them under the method's
    ``seeds``."""
    cams = {c["name"]: c for c in target_cameras}
    stages: list[Stage] = []
    tables_inputs: dict[str, Input] = {}
    tables_cfg: dict[str, dict] = {}
    for exp, e in cls.items():
        settings = dict(e["settings"])
        if e["table"] == "conditioning":  # Fig. 5 drives through the gap world, one environment
            settings = {"kinds": [gapworld.KIND], "envs_per_kind": 1, **settings}
            if list(settings["kinds"]) != [gapworld.KIND]:
                raise ManifestError(run_file, f"experiments.closed_loops.{exp}.settings.kinds",
                                    f"expected [{gapworld.KIND}] (the conditioning table reads paths through the "
                                    f"gap world), got {settings['kinds']!r}")
        sim_settings, nav = split_nav_settings(settings)
        try:
            Settings.from_json(sim_settings)
            nav = resolved_nav(nav)
        except (TypeError, ValueError) as err:  # an unknown Settings field, a bad NavSettings value
            raise ManifestError(run_file, f"experiments.closed_loops.{exp}.settings", str(err)) from None
        exp_cfg = {"table": e["table"], "settings": Settings.from_json(sim_settings).to_json(), "nav": nav,
                   "pairs": []}
        for i, p in enumerate(e["pairs"]):
            inputs, methods, conditions = {}, [], {}
            taken = set(p["policies"]) | set(e["baselines"])
            for m, spec in p["policies"].items():
                # with the experiment's own training (``train``), its policies are trained for it
                sts = policy(spec, e["train"]) if e.get("train") else policy(spec)
                sts = list(sts) if isinstance(sts, (list, tuple)) else [sts]
                folders = [seed_name(m, k) for k in range(len(sts))]
                for f in folders[1:]:
                    if f in taken:  # another method of the pair is named like this seed's folder
                        raise ManifestError(run_file, f"experiments.closed_loops.{exp}.pairs[{i}].policies.{f}",
                                            f"expected a method name other than {f!r}: training seed "
                                            f"{folders.index(f)} of {m!r} drives into that folder")
                    taken.add(f)
                for f, st in zip(folders, sts):
                    inputs[f] = Input(st.out, producer=st)  # the run folder: the runner checks its report
                    if p["conditions"].get(m):
                        conditions[f] = p["conditions"][m]
                train_cam = cams.get(spec["camera"]) if spec["camera"] else None
                methods.append({"name": m, "kind": "policy", "variant": spec["variant"], "camera": spec["camera"],
                                "train_mount_z": train_cam["mount"]["xyz"][2] if train_cam else None,
                                "condition": dict(e["conditioning"], **(p["conditions"].get(m) or {})),
                                "seeds": folders})
            # a built-in controller has no training variance: one trial set
            methods += [{"name": b, "kind": "baseline", "seeds": [b]} for b in e["baselines"]]
            robot = SimRobot.from_manifests(p["robot_file"], p["camera_file"])
            st_pair = closed_loop_stages(out / "closed_loop" / exp / p["name"], inputs, p["robot_file"],
                                         p["camera_file"], settings=settings, conditioning=e["conditioning"],
                                         baselines=tuple(e["baselines"]), conditions=conditions,
                                         tag=f"{exp}/{p['name']}")
            stages += st_pair
            for s in st_pair:
                if isinstance(s, MapStage):
                    tables_inputs[f"maps:{exp}/{p['name']}"] = Input(s.out, producer=s)
                elif isinstance(s, NavigateStage):
                    tables_inputs[f"{exp}/{p['name']}/{s.out.name}"] = Input(s.out, producer=s)
            exp_cfg["pairs"].append({"name": p["name"], "label": p["label"], "robot": robot.to_json(),
                                     "camera_mount_z": p["camera"]["mount"]["xyz"][2], "methods": methods})
        tables_cfg[exp] = exp_cfg
    stages.append(ClosedLoopTablesStage(out / "closed_loop" / "tables", inputs=tables_inputs,
                                        config={"experiments": tables_cfg}, label="closed-loop-tables"))
    return stages
