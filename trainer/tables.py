"""The evaluation's tables: Table I[a] (baselines and ablations), Table I[c] (training
datasets) and the conditioning check as markdown, next to the paper's figures.

``render_tables(result)`` reads an evaluation result (``tables.json``'s content, see
:func:`exaug.trainer.evaluate.evaluate`); nothing here computes a metric.
"""

from __future__ import annotations

from exaug.trainer.stats import format_cell

#: The paper's Table I[a] and I[c] (offline, real Vizbot data), for side-by-side reading.
PAPER_TABLE_A = {
    "Random": {"pga": 0.351, "pcf": 0.939, "pta": None, "j_dagger": 1.483},
    "Imitation Learning": {"pga": 0.751, "pcf": 0.888, "pta": None, "j_dagger": 0.414},
    "DVMPC": {"pga": 0.805, "pcf": 0.889, "pta": None, "j_dagger": 0.358},
    "ExAug wo data aug.": {"pga": 0.801, "pcf": 0.929, "pta": 0.897, "j_dagger": 0.367},
    "ExAug wo geo. loss": {"pga": 0.799, "pcf": 0.919, "pta": 0.848, "j_dagger": 0.333},
    "ExAug (full)": {"pga": 0.833, "pcf": 0.945, "pta": 0.858, "j_dagger": 0.319},
}
PAPER_TABLE_C = {
    "gs+recon+kitti": {"pga": 0.674, "pcf": 0.944, "pta": 0.820, "j": 0.655},
    "gs+recon": {"pga": 0.674, "pcf": 0.950, "pta": 0.815, "j": 0.680},
    "gs+kitti": {"pga": 0.669, "pcf": 0.953, "pta": 0.804, "j": 0.688},
    "recon+kitti": {"pga": 0.387, "pcf": 0.775, "pta": 0.767, "j": 1.170},
    "gs": {"pga": 0.647, "pcf": 0.954, "pta": 0.816, "j": 0.713},
    "recon": {"pga": 0.229, "pcf": 0.747, "pta": 0.756, "j": 1.067},
    "kitti": {"pga": 0.206, "pcf": 0.751, "pta": 0.759, "j": 1.177},
}
DATASETS = ("gs", "recon", "kitti")


def _fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def render_tables(result: dict) -> str:
    """Markdown of an evaluation result: Table I[a], Table I[c] when it has rows, the conditioning
    check when it ran, and the definitions."""
    robot = (f"held-out robot {result['robot']['name']}: r_s = {result['robot']['radius']} m, "
             f"w_l = {result['robot']['w_max']} rad/s; {result['samples']} samples")
    lines = []
    if result.get("table_a_paper"):
        cam = (result.get("cameras") or {}).get("table_a_paper")
        lines += [f"## Table I[a]: baselines and ablations, the paper's setting ({robot}, collisions against "
                  f"{result.get('pcf_source_paper', result['pcf_source'])})", "",
                  f"Scored on the true views of {cam} at its own mount along the recorded paths of held-out "
                  "worlds (evaluation datasets no policy trained on); ExAug trained on shards rendered for "
                  f"{cam}, imitation learning and wo data aug. on the source views.", "",
                  *_table_a_rows(result["table_a_paper"])]
        if result.get("significance_a_paper"):
            lines += ["", *_significance(result["significance_a_paper"])]
        lines += _predictor_rows(result["table_a_paper"])
        near = _near_obstacle(result.get("near_obstacle") or {})
        if near:
            lines += ["", *near]
    if result["table_a"]:
        if result.get("table_a_paper"):
            lines += ["", f"## Table I[a], robustness test (cross-camera): ExAug trained for another camera, "
                      f"scored through {(result.get('cameras') or {}).get('table_a')}'s renders of the training "
                      f"datasets' held-out episodes ({robot}, collisions against {result['pcf_source']})", ""]
        else:
            lines += [f"## Table I[a]: baselines and ablations ({robot}, collisions against "
                      f"{result['pcf_source']})", ""]
        lines += _table_a_rows(result["table_a"])
        if result.get("significance_a"):
            lines += ["", *_significance(result["significance_a"])]
        lines += _predictor_rows(result["table_a"])
    if result["table_c"]:
        lines += ["", "## Table I[c]: training datasets", "",
                  "| GS | RECON | KITTI | seeds | PGA | PCF | PTA | J | paper PGA | paper PCF | paper PTA | paper J |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in result["table_c"]:
            ticks = " | ".join("✓" if d in r["datasets"] else " " for d in DATASETS)
            p = PAPER_TABLE_C.get("+".join(d for d in DATASETS if d in r["datasets"]), {})
            lines.append(f"| {ticks} | {r.get('seeds', 1)} | {_cell(r, 'pga')} | {_cell(r, 'pcf')} | {_cell(r, 'pta')} | "
                         f"{_cell(r, 'j')} | {_fmt(p.get('pga'))} | {_fmt(p.get('pcf'))} | {_fmt(p.get('pta'))} | "
                         f"{_fmt(p.get('j'))} |")
        if result.get("significance_c"):
            lines += ["", *_significance(result["significance_c"])]
    c = result.get("conditioning")
    if c:
        lines += ["", "## Robot conditioning", "",
                  "| r_s (m) | " + " | ".join(f"{r:.2f}" for r in c["radii"]) + " |",
                  "|---|" + "---|" * len(c["radii"]),
                  f"| clearance (m), {c.get('samples_contested', '?')} contested samples | "
                  + " | ".join(_fmt(x) for x in c["clearance_m"]) + " |",
                  f"| clearance (m), all {c['samples_with_cloud']} samples with obstacles | "
                  + " | ".join(_fmt(x) for x in c.get("clearance_all_m", [None] * len(c["radii"]))) + " |", "",
                  "| w_l (rad/s) | " + " | ".join(f"{w:.2f}" for w in c["w_limits"]) + " |",
                  "|---|" + "---|" * len(c["w_limits"]),
                  "| turning (rad) | " + " | ".join(_fmt(x) for x in c["turning_rad"]) + " |", "",
                  *([f"Clearance gain from r_s = {c['radii'][0]:g} to {c['radii'][-1]:g} m over {c['seeds']} "
                     f"training seeds: {format_cell(c['clearance_gain_ci'])} m (95 % interval; beyond 0: "
                     f"**{c['clearance_gain_significant']}**).", ""] if c.get("clearance_gain_ci") else []),
                  f"Clearance grows with r_s: **{c['clearance_increases_with_radius']}**; "
                  f"turning shrinks with lower w_l: **{c['turning_decreases_with_lower_w_limit']}**."]
    lines += ["", "Definitions: " + result["definitions"]]
    return "\n".join(lines) + "\n"



def _cell(r: dict, k: str) -> str:
    """A metric of a row, with its 95 % interval when the row has one: ``0.461 [0.43, 0.49]``."""
    iv = (r.get("ci") or {}).get(k)
    if r.get(k) is None or iv is None:
        return _fmt(r.get(k))
    return format_cell({"mean": r[k], "lo": iv["lo"], "hi": iv["hi"]})


def _seeds(rows: list[dict]) -> bool:
    """Whether any row has intervals (evaluations before them have none: no seeds column)."""
    return any("ci" in r for r in rows)


def _table_a_rows(rows: list[dict]) -> list[str]:
    iv = _seeds(rows)
    out = ["| Method |" + (" seeds |" if iv else "") + " PGA | PCF | PTA | J† | paper PGA | paper PCF | paper PTA | "
           "paper J† |", "|---|" + ("---|" if iv else "") + "---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = PAPER_TABLE_A.get(r["label"], {})
        seeds = (f" {r.get('seeds', 1) if r.get('runs') and r['runs'][0] else '–'} |") if iv else ""
        out.append(f"| {r['label']} |{seeds} {_cell(r, 'pga')} | {_cell(r, 'pcf')} | {_cell(r, 'pta')} | "
                   f"{_cell(r, 'j_dagger')} | {_fmt(p.get('pga'))} | {_fmt(p.get('pcf'))} | {_fmt(p.get('pta'))} | "
                   f"{_fmt(p.get('j_dagger'))} |")
    return out


def _predictor_rows(rows: list[dict]) -> list[str]:
    """The closed-loop predictors of Table I[a]'s trained methods (evaluation/predictors.py)."""
    rows = [r for r in rows if r.get("predictors")]
    if not rows:
        return []

    def pct(x):
        return "-" if x is None else f"{100 * x:.0f} %"

    loc = rows[0]["predictors"].get("localisation", "confirmed")
    out = ["", f"Closed-loop predictors (offline, same evaluation shards; replay with localisation `{loc}`):", "",
           "| Method | PGA off-path | false localisation (nodes >= 2 ahead) | own node found | lead (nodes) | "
           "steps ahead | t_1 <= 0.5 in contact | t_1 > 0.5 free |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = r["predictors"]
        lead = "-" if p.get("loc_lead") is None else f"{p['loc_lead']:+.2f}"
        contact = pct(p.get("t1_contact")) + (f" (n = {int(p['t1_contact_n'])})" if p.get("t1_contact_n") else "")
        out.append(f"| {r['label']} | {_fmt(p.get('pga_offpath'))} | {pct(p.get('false_loc'))} | "
                   f"{pct(p.get('loc_hit'))} | {lead} | {pct(p.get('loc_ahead'))} | {contact} | "
                   f"{pct(p.get('t1_free'))} |")
    return out


#: How a significance line names a metric, and which sign is better.
_METRIC_NAMES = {"pga": ("PGA", 1), "pcf": ("PCF", 1), "j_dagger": ("J†", -1), "j": ("J", -1)}


def _significance(sig: list[dict]) -> list[str]:
    """One line per (other method, metric): the paired difference and whether it is significant."""
    if not sig:
        return []
    out = [f"Paired differences (95 % bootstrap interval over seeds and samples), {sig[0]['reference']} minus:", ""]
    for d in sig:
        name, better = _METRIC_NAMES.get(d["metric"], (d["metric"], 1))
        verdict = "not significant"
        if d["significant"]:
            verdict = "significant, " + ("better" if d["diff"] * better > 0 else "worse")
        out.append(f"- {d['other']}, {name}: {d['diff']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] ({verdict})")
    return out


def _near_obstacle(near: dict) -> list[str]:
    """How often the evaluation datasets' recorded goal paths pass within r_s of an obstacle."""
    near = {k: v for k, v in near.items() if v}
    if not near:
        return []
    radii = next(iter(near.values()))["r_s"]
    out = ["Goal paths (the next pair_window frames) of the evaluation data passing within r_s of an obstacle:", "",
           "| evaluation dataset | paths | " + " | ".join(f"r_s = {r:g} m" for r in radii) + " |",
           "|---|---|" + "---|" * len(radii)]
    for name, v in near.items():
        out.append(f"| {name} | {v['n_paths']} | " + " | ".join(_fmt(x) for x in v["paths"]) + " |")
    return out


def definitions(band: tuple[float, float] | None) -> str:
    """The metric definitions printed under the tables; ``band`` the body height band [m] of the
    evaluation shards (None when they differ)."""
    where = f"{band[0]:g}-{band[1]:g} m" if band else "its shard's height band"
    return (
        "PGA = fraction of samples whose last waypoint is within max(pga_abs, pga_rel*|p_gt|) of the goal "
        f"position; PCF = fraction whose robot cylinder (r_s, {where} above the local ground) touches no scene "
        "point at any waypoint or mid-command pose (true mesh where the shard has truth, else I_c's cloud); PTA = "
        "fraction of waypoints where t_i > 0.5 agrees with t_gt from I_c's cloud; J = J_pose + w_g J_geo + w_d "
        "J_diff + w_t J_trav, J† without J_trav (w = 5e3, 0.025, 0.25)."
    )
