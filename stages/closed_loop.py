"""Named closed-loop experiments of a run manifest (``experiments.closed_loops``) and their tables.

Each experiment lists (robot, camera) pairs; each pair gets its own maps (recorded with that
robot's camera) and one trial set per method (a trained policy, optionally under r_s / ω_l
overrides, or a built-in controller)::

    OUT/closed_loop/<experiment>/<pair>/maps/
    OUT/closed_loop/<experiment>/<pair>/<method>/     trials/*/{trial.json, birdseye.png, video.mp4}, summary
    OUT/closed_loop/tables/tables.md, tables.json      Table I[b] / Table II / Fig. 5 / new robots
                          /paths_<experiment>_<pair>.png  (conditioning tables) every condition's path

``table`` says what an experiment fills:

* ``cameras``: Table I[b] (TC / GA / CF per world kind and camera type, indoor gs and
  outdoor recon), the paper's figures beside the rows whose pair ``label`` is the paper's
  camera type (spherical, wide FoV, narrow FoV).
* ``heights``: Table II (camera mounted 0.3 m vs 0.6 m); a policy "saw this height" when its
  training camera is mounted at the pair camera's height.
* ``conditioning``: Fig. 5 (the gap world, exaug.sim.gapworld): which way each condition
  passed the partition (the gap or round it), its minimum body clearance, path and turning.
* ``robots``: new robots (LoCoBot-like, double-size Vizbot).

With ``experiments.seeds: N`` every trained method drives once per training seed (folders
``<method>``, ``<method>.s1`` ... ``<method>.s<N-1>``). A table row pools the trials of all its
seeds: TC / GA / CF / SPL are means over every trial of every seed, and GA, CF and TC carry a
95 % interval from a two-level bootstrap over seeds and trials (exaug.trainer.stats.interval).
Table I[b] and the new-robots table also give the paired difference of ExAug (full) minus each
other method of the pair on GA and CF (stats.paired_difference, trials paired by trial key).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from exaug.evaluation.methods import BASELINE_LABEL, VARIANT_LABEL
from exaug.evaluation.metrics import summarise
from exaug.evaluation.paper import PAPER_FIG5, PAPER_ROBOTS, PAPER_TABLE_B, PAPER_TABLE_II
from exaug.evaluation.trials import body_clearance
from exaug.navigation.topomap import TopoMap
from exaug.pipeline.runner import PartResult, Stage
from exaug.sim import gapworld
from exaug.sim.obstacles import SimWorld
from exaug.sim.pictures import write_png
from exaug.sim.robot import SimRobot
from exaug.trainer import stats

#: The table's environment column of a world kind (row labels of the methods: exaug.evaluation.methods).
KIND_ENV = {"gs": "Indoor", "recon": "Outdoor", "gap": "Indoor (gap)"}


# ----------------------------------------------------------------------------- the tables


def _f(x) -> str:
    return "–" if x is None else f"{x:.2f}"


def _paper(t) -> list[str]:
    return ["–", "–", "–"] if t is None else [f"{v:.3f}" for v in t]


def _cell(s: dict, k: str) -> str:
    """``0.44 [0.30, 0.58]``: a pooled row's mean of metric ``k`` and its 95 % interval."""
    return stats.format_cell({"mean": s[k], **s["ci"][k]}, digits=2)


#: The metrics whose cells carry an interval, and those the significance lines compare.
CI_METRICS = ("GA", "CF", "TC")
DIFF_METRICS = ("GA", "CF")


def _folders(m: dict) -> list[str]:
    """The trial-set folders of method ``m``, one per training seed, seed 0 first."""
    return list(m.get("seeds") or [m["name"]])


def pooled(seeds: list[tuple[str, dict]]) -> dict:
    """A table row of one method from its seeds' trials (``[(folder, {trial key: row})]``, rows
    as in a NavigateStage's summary.json ``trials``): exaug.sim.metrics.summarise over every
    trial of every seed, plus ``seeds``, ``ci`` ({GA, CF, TC: {lo, hi}}, 95 %, bootstrap over
    seeds and trials) and ``per_seed`` (each seed's means)."""
    s = summarise([r for _f, rows in seeds for r in rows.values()])
    s["seeds"] = len(seeds)
    s["ci"] = {}
    for k in CI_METRICS:
        iv = stats.interval([np.array([float(r[k]) for r in rows.values()]) for _f, rows in seeds])
        s["ci"][k] = {"lo": iv["lo"], "hi": iv["hi"]}
    s["per_seed"] = [{"folder": f, "trials": len(rows),
                      **{k: float(np.mean([float(r[k]) for r in rows.values()])) for k in ("GA", "CF", "TC", "SPL")}}
                     for f, rows in seeds]
    return s


def paired_seeds(a: list[tuple[str, dict]], b: list[tuple[str, dict]], metric: str) -> dict | None:
    """stats.paired_difference of ``metric`` between two methods' seeds (as :func:`pooled` takes
    them) on the trials they share, paired by trial key (methods of one pair drive the same
    worlds and trials).  Seed k pairs with seed k; a one-seed side (a baseline: no training
    variance) is tiled across the other's seeds; with two different seed counts the first
    min(S_a, S_b) pair.  None when they share no trial."""
    ra, rb = [rows for _f, rows in a], [rows for _f, rows in b]
    if len(ra) != len(rb):
        if len(rb) == 1:
            rb = rb * len(ra)
        elif len(ra) == 1:
            ra = ra * len(rb)
        else:
            n = min(len(ra), len(rb))
            ra, rb = ra[:n], rb[:n]
    xa, xb = [], []
    for ta, tb in zip(ra, rb):
        keys = sorted(set(ta) & set(tb))
        if keys:
            xa.append(np.array([float(ta[k][metric]) for k in keys]))
            xb.append(np.array([float(tb[k][metric]) for k in keys]))
    return stats.paired_difference(xa, xb) if xa else None


def _diff_text(d: dict) -> str:
    return (f"{d['mean']:+.2f} [{d['lo']:.2f}, {d['hi']:.2f}] "
            f"({'significant' if d['significant'] else 'not significant'})")


SIGNIFICANCE_NOTE = ("Significance: ExAug (full) minus each other method of the same pair, paired by trial "
                     "(the same worlds, starts and obstacles), 95 % bootstrap over training seeds and trials; "
                     "a baseline's single trial set is paired with every seed; significant when the interval "
                     "excludes 0.")


def method_label(m: dict) -> str:
    if m["kind"] == "baseline":
        return BASELINE_LABEL.get(m["name"], m["name"])
    lab = VARIANT_LABEL.get(m["variant"], m["variant"])
    return f"{lab} [{m['camera'] or 'source views'}]"


class ClosedLoopTablesStage(Stage):
    """Table I[b] / Table II / Fig. 5 / new robots of ``experiments.closed_loops``, beside the paper's.

    ``inputs``: ``<experiment>/<pair>/<folder>`` -> NavigateStage outputs (one folder per training
    seed of a method), ``maps:<experiment>/<pair>`` -> MapStage outputs.  ``config``:
    {"experiments": {name: {table, settings, pairs: [{name, label, robot (SimRobot json),
    camera_mount_z, methods: [{name, kind, variant, camera, train_mount_z, condition, seeds:
    [folder, ...] (default [name])}]}]}}}.

    tables.json: {experiment: [row, ...], "significance": {experiment: [difference, ...]}}; a
    row of cameras / heights / robots has the pooled means, ``trials``, ``seeds``, ``ci`` and
    ``per_seed`` (see :func:`pooled`)."""

    name = "closed-loop-tables"
    version = "3"  # rows pool every training seed, with 95 % intervals and significance lines

    def partitions(self):
        return ["tables"]

    def _summary(self, exp, pair, method) -> dict:
        return json.loads((Path(self.inputs[f"{exp}/{pair}/{method}"].path) / "summary.json").read_text())

    def _seed_rows(self, exp, pair, m: dict, kind: str | None = None) -> list[tuple[str, dict]]:
        """``[(folder, {trial key: row})]`` of method ``m``, one per training seed (seed 0 first);
        the rows are its summary.json's ``trials`` (GA, CF, TC, SPL, ..., ``kind``: the world
        kind summary.json's per-kind summary groups by), only those of world kind ``kind`` when
        given; a seed with no such trial is left out."""
        out = []
        for f in _folders(m):
            rows = self._summary(exp, pair, f).get("trials") or {}
            rows = {k: r for k, r in sorted(rows.items()) if kind is None or r.get("kind") == kind}
            if rows:
                out.append((f, rows))
        return out

    def _significance(self, where: str, p: dict, seeds: dict[str, list], doc_row: dict) -> tuple[list, list]:
        """Markdown lines and tables.json entries of ExAug (full) minus each other method of pair
        ``p`` (``seeds``: method name -> its _seed_rows)."""
        ref = next((m for m in p["methods"] if m.get("variant") == "full" and seeds.get(m["name"])), None)
        lines, js = [], []
        if ref is None:
            return lines, js
        for m in p["methods"]:
            if m is ref or not seeds.get(m["name"]):
                continue
            ds = {k: paired_seeds(seeds[ref["name"]], seeds[m["name"]], k) for k in DIFF_METRICS}
            ds = {k: d for k, d in ds.items() if d is not None}
            if not ds:
                continue
            lines.append(f"- {where}: {method_label(ref)} − {method_label(m)}: "
                         + "; ".join(f"{k} {_diff_text(d)}" for k, d in ds.items()))
            js.append({**doc_row, "pair": p["name"], "reference": ref["name"], "method": m["name"], **ds})
        return lines, js

    def _trials(self, exp, pair, method) -> list[dict]:
        d = Path(self.inputs[f"{exp}/{pair}/{method}"].path) / "trials"
        return [json.loads((t / "trial.json").read_text()) for t in sorted(d.iterdir()) if (t / "trial.json").is_file()]

    def process(self, key, work):
        sections, doc, sig = [], {}, {}
        for exp, e in self.config["experiments"].items():
            fn = {"cameras": self._cameras, "heights": self._heights, "conditioning": self._conditioning,
                  "robots": self._robots}[e["table"]]
            md, js = fn(exp, e, work)
            if isinstance(js, tuple):  # (rows, significance)
                js, sig[exp] = js
            nav = e.get("nav")
            if nav:  # one navigator drives every policy row of an experiment
                md += (f"\n\nNavigator of every policy row: localisation `{nav['localisation']}`"
                       + (f" (confirm_steps {nav['confirm_steps']})" if nav["localisation"] == "confirmed" else "")
                       + f", input mask {'on' if nav['input_mask'] else 'off'}, N_t {nav['n_t']}, d_l {nav['d_l']} m, "
                       f"θ_l {nav['theta_l']} rad.")
            sections.append(md)
            doc[exp] = js
        doc["significance"] = sig
        (work / "tables.md").write_text("\n\n".join(sections) + "\n")
        (work / "tables.json").write_text(json.dumps(doc, indent=1))
        return PartResult(counts={"items_in": len(self.inputs), "items_out": len(sections)})

    def finalize(self, results, parts, final):
        for p in sorted(parts["tables"].iterdir()):
            if not p.name.startswith("_"):
                shutil.move(str(p), final / p.name)
        return {}

    # -- Table I[b]
    def _cameras(self, exp, e, work):
        kinds = e["settings"]["kinds"]
        lines = [f"### {exp}: Table I[b] analogue (closed loop per camera type; every trial of every training "
                 "seed pooled, 95 % intervals)", "",
                 "| Env. | Method | Cam. type | seeds | trials | TC | GA | CF | SPL | paper TC | paper GA | paper CF |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        js, sig_md, sig = [], [], []
        for kind in kinds:
            env = KIND_ENV.get(kind, kind)
            for p in e["pairs"]:
                seeds = {}
                for m in p["methods"]:
                    seeds[m["name"]] = self._seed_rows(exp, p["name"], m, kind)
                    if not seeds[m["name"]]:
                        continue
                    s = pooled(seeds[m["name"]])
                    paper = PAPER_TABLE_B.get((env, "ExAug", p["label"])) if m.get("variant") == "full" else None
                    if m.get("variant") == "dvmpc":
                        paper = PAPER_TABLE_B.get((env, "DVMPC", p["label"]))
                    lines.append(f"| {env} | {method_label(m)} | {p['label']} | {s['seeds']} | {s['trials']} | "
                                 f"{_cell(s, 'TC')} | {_cell(s, 'GA')} | {_cell(s, 'CF')} | {_f(s['SPL'])} | "
                                 + " | ".join(_paper(paper)) + " |")
                    js.append({"env": env, "pair": p["name"], "camera": p["label"], "method": m["name"], **s,
                               "paper": paper})
                md, sj = self._significance(f"{env}, {p['label']}", p, seeds, {"env": env, "kind": kind})
                sig_md += md
                sig += sj
            ran_dvmpc = any(m.get("variant") == "dvmpc" for p in e["pairs"] for m in p["methods"])
            if not ran_dvmpc and any(k[0] == env and k[1] == "DVMPC" for k in PAPER_TABLE_B):
                lines.append(f"| {env} | DVMPC (not run here) | spherical | – | – | – | – | – | – | "
                             + " | ".join(_paper(PAPER_TABLE_B[(env, 'DVMPC', 'spherical')])) + " |")
        if sig_md:
            lines += ["", SIGNIFICANCE_NOTE, "", *sig_md]
        return "\n".join(lines), (js, sig)

    # -- Table II
    def _heights(self, exp, e, work):
        lines = [f"### {exp}: Table II analogue (camera height; every world kind together)", "",
                 "| Method | Configuration | saw this height | seeds | trials | TC | GA | CF | SPL | paper row | "
                 "paper TC | paper GA | paper CF |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        js = []
        for p in e["pairs"]:
            z = float(p["camera_mount_z"])
            for m in p["methods"]:
                seeds = self._seed_rows(exp, p["name"], m)
                if not seeds:
                    continue
                s = pooled(seeds)
                saw = None if m["kind"] == "baseline" or m["train_mount_z"] is None else \
                    abs(float(m["train_mount_z"]) - z) < 1e-6
                row = None
                if saw is True:
                    row = "ExAug"
                elif saw is False or (m["kind"] == "policy" and m["camera"] is None):
                    row = "DVMPC"  # the paper's policy trained without the target height
                paper = PAPER_TABLE_II.get((row, round(z, 1))) if row else None
                lines.append(f"| {method_label(m)} | {p['label']} | {'–' if saw is None else ('yes' if saw else 'no')} | "
                             f"{s['seeds']} | {s['trials']} | {_cell(s, 'TC')} | {_cell(s, 'GA')} | {_cell(s, 'CF')} | "
                             f"{_f(s['SPL'])} | {row or '–'} | " + " | ".join(_paper(paper)) + " |")
                js.append({"pair": p["name"], "configuration": p["label"], "camera_z_m": z, "method": m["name"],
                           "saw_height": saw, **s, "paper_row": row, "paper": paper})
        lines += ["", "The paper's Table II compares ExAug, trained once per camera height, with DVMPC, "
                      "which saw neither; here the comparator is the same ExAug trained for the other height."]
        return "\n".join(lines), js

    # -- Fig. 5
    def _conditioning(self, exp, e, work):
        lines = [f"### {exp}: Fig. 5 analogue (robot conditioning in the gap world: gap "
                 f"{gapworld.GAP_WIDTH:.2f} m wide, a way round {gapworld.ROUND_WIDTH:.1f} m wide)", "",
                 "| Pair | Method | seed | r_s (m) | ω_l (rad/s) | trial | way past the partition | crossing y (m) | "
                 "min body clearance (m) | GA | CF | path (m) | time (s) | mean abs ω | max abs Δω per step |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        js = []
        sw = None
        for p in e["pairs"]:
            robot = SimRobot.from_json(p["robot"])
            paths = {}
            for m in p["methods"]:
                cond = m.get("condition") or {}
                rs = float(cond.get("radius") or robot.radius)
                wl = float(cond.get("w_limit") or robot.w_max)
                for seed, t in ((k, t) for k, f in enumerate(_folders(m)) for t in self._trials(exp, p["name"], f)):
                    pose = np.asarray(t["log"]["pose"], np.float64)
                    cmd = np.asarray(t["log"]["cmd"], np.float64).reshape(-1, 2)
                    if sw is None or t["spec"]["obstacles"]:
                        sw = _gap_world(t["spec"]["obstacles"])
                    way = gapworld.passage(pose[:, :2])
                    clear = min(body_clearance(sw, float(x), float(y), robot) for x, y in pose[::2, :2]) - robot.radius
                    w = cmd[:, 1] if len(cmd) else np.zeros(1)
                    dw = float(np.abs(np.diff(w)).max()) if len(w) > 1 else 0.0
                    met = t["metrics"]
                    row = {"pair": p["name"], "method": m["name"], "seed": seed, "folder": _folders(m)[seed],
                           "trial": t["key"], "r_s": rs, "w_l": wl,
                           "way": way["way"], "crossing_y_m": way["y_m"],
                           "min_body_clearance_m": round(float(clear), 3) if math.isfinite(clear) else None,
                           "GA": met["GA"], "CF": met["CF"], "path_length_m": met["path_length_m"],
                           "time_s": met["time_s"], "mean_abs_w": float(np.abs(w).mean()), "max_abs_dw": dw}
                    js.append(row)
                    paths.setdefault(f"{m['name']} (r_s {rs:g}, w_l {wl:g})", pose[:, :2])
                    lines.append(f"| {p['label']} | {method_label(m)} {m['name']} | {seed} | {rs:g} | {wl:g} | {t['key']} | "
                                 f"{way['way']} | {_f(way['y_m'])} | {_f(row['min_body_clearance_m'])} | "
                                 f"{int(met['GA'])} | {int(met['CF'])} | {met['path_length_m']:.1f} | "
                                 f"{met['time_s']:.1f} | {row['mean_abs_w']:.2f} | {dw:.2f} |")
            maps = Path(self.inputs[f"maps:{exp}/{p['name']}"].path)
            node_xy = None
            for d in sorted(maps.iterdir()):
                if (d / "map.json").is_file():
                    node_xy = TopoMap.load(d).node_pose[:, :2]
                    break
            img = gapworld.draw_paths(paths, node_xy)
            write_png(work / f"paths_{exp}_{p['name']}.png", img)
        lines += ["", f"Paper (Fig. 5, qualitative): {PAPER_FIG5['radius']}; {PAPER_FIG5['w_limit']}.",
                  f"Paths: paths_{exp}_<pair>.png (this folder; each condition's first trial of seed 0). The body clearance is the physical robot's "
                  "(its own radius), whatever r_s the policy was told."]
        return "\n".join(lines), js

    # -- new robots
    def _robots(self, exp, e, work):
        lines = [f"### {exp}: new robots (every world kind together)", "",
                 "| Robot | r (m) | v_max (m/s) | ω_max (rad/s) | camera z (m) | Method | seeds | trials | TC | GA | CF "
                 "| SPL |",
                 "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        js, sig_md, sig = [], [], []
        for p in e["pairs"]:
            r = p["robot"]
            seeds = {}
            for m in p["methods"]:
                seeds[m["name"]] = self._seed_rows(exp, p["name"], m)
                if not seeds[m["name"]]:
                    continue
                s = pooled(seeds[m["name"]])
                lines.append(f"| {p['label']} | {r['radius']:g} | {r['v_max']:g} | {r['w_max']:g} | "
                             f"{p['camera_mount_z']:g} | {method_label(m)} | {s['seeds']} | {s['trials']} | "
                             f"{_cell(s, 'TC')} | {_cell(s, 'GA')} | {_cell(s, 'CF')} | {_f(s['SPL'])} |")
                js.append({"pair": p["name"], "robot": r["name"], "method": m["name"], **s})
            md, sj = self._significance(p["label"], p, seeds, {"robot": r["name"]})
            sig_md += md
            sig += sj
        if sig_md:
            lines += ["", SIGNIFICANCE_NOTE, "", *sig_md]
        lines += ["", f"Paper: {PAPER_ROBOTS}."]
        return "\n".join(lines), (js, sig)


def _gap_world(obstacles):
    world, _route = gapworld.build_gap_world(gapworld.params(8))
    return SimWorld(world, obstacles or None)


# ----------------------------------------------------------------------------- predictor ranks


def spearman(x: list[float], y: list[float]) -> float | None:
    """Spearman's rank correlation of paired values (average ranks for ties); None for fewer than
    three pairs or a constant side."""
    if len(x) < 3:
        return None

    def ranks(v):
        v = np.asarray(v, np.float64)
        order = np.argsort(v, kind="stable")
        r = np.empty(len(v))
        r[order] = np.arange(len(v), dtype=np.float64)
        for u in np.unique(v):  # ties share their mean rank
            r[v == u] = r[v == u].mean()
        return r

    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return float(np.corrcoef(rx, ry)[0, 1])


#: The offline columns a predictor-ranks table compares with the closed loop: (key, label, higher
#: is better).  PGA and PCF are Table I[a]'s own; the rest are evaluation/predictors.py's.
RANKED = (("pga", "PGA", True), ("pcf", "PCF", True), ("pga_offpath", "PGA off-path", True),
          ("false_loc", "false localisation", False), ("loc_hit", "own node found", True),
          ("loc_lead", "localisation lead", False), ("t1_contact", "t_1 fires in contact", True))


class PredictorRanksStage(Stage):
    """How well each offline metric ranks the closed loop's policies (issue 22, item 6).

    ``inputs``: ``eval`` -> the EvaluateStage output (tables.json's ``closed_loop_predictors``:
    the closed loop's policies scored offline on the evaluation shards of its world kinds),
    ``navigate:<row>`` -> each policy row's NavigateStage output.  ``config``: {"rows": [row, ...]}.
    Output ``ranks.md`` / ``ranks.json``: per row the offline columns beside closed-loop GA / CF,
    and per column Spearman's ρ with GA over the rows (sign-adjusted: +1 means the column, read
    the right way up, orders the policies exactly as the closed loop does)."""

    name = "closed-loop-predictors"
    version = "1"

    def partitions(self):
        return ["ranks"]

    def process(self, key, work):
        ev = json.loads((Path(self.inputs["eval"].path) / "tables.json").read_text())
        offline = {r["label"]: r for r in (ev.get("closed_loop_predictors") or {}).get("rows", [])}
        rows = []
        for name in self.config["rows"]:
            summ = json.loads((Path(self.inputs[f"navigate:{name}"].path) / "summary.json").read_text())["summary"]
            o = offline.get(name) or {}
            vals = {k: (o.get("predictors") or {}).get(k, o.get(k)) for k, _l, _h in RANKED}
            rows.append({"row": name, "GA": summ["all"]["GA"], "CF": summ["all"]["CF"],
                         "GA_no_obstacles": (summ.get("no_obstacles") or {}).get("GA"), "trials": summ["all"]["trials"],
                         **vals})
        rho = {}
        for k, _label, higher in RANKED:
            pairs = [(r[k], r["GA"]) for r in rows if r[k] is not None and r["GA"] is not None]
            r_ = spearman([p[0] for p in pairs], [p[1] for p in pairs])
            rho[k] = {"rho": None if r_ is None else (r_ if higher else -r_), "n": len(pairs)}
        head = "| row | trials | GA | CF | " + " | ".join(label for _k, label, _h in RANKED) + " |"
        md = ["## Offline metrics against the closed loop", "",
              f"The closed loop's policies scored offline on {', '.join(Path(s).stem for s in (ev.get('closed_loop_predictors') or {}).get('shards', []))} "
              "(evaluation/predictors.py); ρ = Spearman's rank correlation with closed-loop GA over the rows, "
              "sign-adjusted so that +1 orders the policies as the closed loop does.", "", head,
              "|---|---|---|---|" + "---|" * len(RANKED)]
        for r in rows:
            md.append(f"| {r['row']} | {r['trials']} | {r['GA']:.2f} | {r['CF']:.2f} | "
                      + " | ".join(_f(r[k]) for k, _l, _h in RANKED) + " |")
        md.append("| **ρ with GA** | | | | " + " | ".join(
            "–" if rho[k]["rho"] is None else f"{rho[k]['rho']:+.2f}" for k, _l, _h in RANKED) + " |")
        (work / "ranks.md").write_text("\n".join(md) + "\n")
        (work / "ranks.json").write_text(json.dumps({"rows": rows, "spearman": rho}, indent=1))
        return PartResult(counts={"items_in": len(rows), "items_out": len(rows)})

    def finalize(self, results, parts, final):
        for p in sorted(parts["ranks"].iterdir()):
            if not p.name.startswith("_"):
                shutil.move(str(p), final / p.name)
        return {}
