"""The paper's published closed-loop figures, against which the closed-loop tables stage
(:class:`exaug.stages.closed_loop.ClosedLoopTablesStage`) prints its rows.  Data only.

They sit below the stages, not in the experiments layer: the tables stage reads them when it
renders, and handing them to it through its config would change its fingerprint.  The offline
tables' (Table I[a], I[c]) figures are :mod:`exaug.trainer.tables`'.
"""

#: The paper's closed-loop figures (TC, GA, CF), from /work/shared/paper/exaug.tex:
#: Table I[b] ("Closed-loop navigation using a real robot", a Vizbot) and Table II
#: ("Comparing performances with perturbed viewpoint").
PAPER_TABLE_B = {
    ("Indoor", "DVMPC", "spherical"): (0.678, 0.389, 0.611),
    ("Indoor", "ExAug", "spherical"): (0.939, 0.889, 0.944),
    ("Indoor", "ExAug", "wide FoV"): (0.817, 0.556, 0.944),
    ("Indoor", "ExAug", "narrow FoV"): (0.689, 0.500, 0.722),
    ("Outdoor", "DVMPC", "spherical"): (0.528, 0.278, 0.889),
    ("Outdoor", "ExAug", "spherical"): (0.881, 0.722, 0.944),
    ("Outdoor", "ExAug", "wide FoV"): (0.853, 0.722, 0.833),
    ("Outdoor", "ExAug", "narrow FoV"): (0.817, 0.500, 0.833),
}
PAPER_TABLE_II = {
    ("DVMPC", 0.6): (0.831, 0.722, 0.722), ("DVMPC", 0.3): (0.678, 0.389, 0.611),
    ("ExAug", 0.6): (0.961, 0.889, 0.889), ("ExAug", 0.3): (0.939, 0.889, 0.944),
}
#: The paper's Fig. 5 and LoCoBot results are qualitative (its words, summarised).
PAPER_FIG5 = {"radius": "r_s = 1.0 m takes an alternative path around the obstacle (the shortest one would "
                        "collide with its footprint) and reaches the goal",
              "w_limit": "a limited ω_l cannot take sharp manoeuvres and takes a smoother trajectory"}
PAPER_ROBOTS = ("LoCoBot: reaches the goal avoiding unseen obstacles outdoors despite a higher camera and a "
                "smaller ω range (qualitative, no figures)")

