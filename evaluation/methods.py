"""The one registry of the methods the paper's tables compare, and their row labels.

* the trainer's variants (:data:`exaug.trainer.variants.VARIANTS`: full, no-geo, no-aug, imitation);
* the rows beyond them that train a policy: ``dvmpc`` (the DVMPC baseline, stages/train.py),
  ``offpath`` (full ExAug with off-path views), ``oracle`` (full ExAug on the evaluation camera's
  true views);
* the built-in controllers a closed loop runs without a trained policy (:data:`BUILTIN_CONTROLLERS`).

Every label a table prints is here (the experiments layer's planner, the closed-loop tables
stage); the label strings are part of the stages' configs, so they are fingerprinted: changing one
retrains nothing but re-evaluates the tables that print it.  Cheap to import: no torch, no
simulator.
"""

from __future__ import annotations

from exaug.trainer.variants import VARIANTS

#: The controllers a closed loop runs without a trained policy (the baselines beside the
#: navigator): the one list the closed-loop stages and their manifests name them from.
BUILTIN_CONTROLLERS = ("replay", "random")

#: ``table_a.offpath``'s row (beyond the paper) and ``table_a.oracle``'s: trained as ``full``.
OFFPATH_VARIANT = "offpath"
ORACLE_VARIANT = "oracle"
#: The DVMPC baseline (experiments.dvmpc), trained on source views by a trainer of its own.
DVMPC = "dvmpc"

#: Row labels of the methods that train a policy (the closed-loop tables; Table I[a] but for
#: :data:`TABLE_A_LABEL`'s overrides).
VARIANT_LABEL = {"imitation": "Imitation Learning", "no-aug": "ExAug wo data aug.", "no-geo": "ExAug wo geo. loss",
                 "full": "ExAug (full)", DVMPC: "DVMPC", OFFPATH_VARIANT: "ExAug + off-path (beyond the paper)",
                 ORACLE_VARIANT: "Oracle (true views)"}
#: Row labels of the built-in controllers.
BASELINE_LABEL = {"random": "Random", "replay": "Replay (the map's commands, open loop)"}
#: Where Table I[a] (the offline table) labels a row otherwise than the closed-loop tables.
TABLE_A_LABEL = {**VARIANT_LABEL, ORACLE_VARIANT: "Oracle (true views of the evaluation camera)",
                 "random": BASELINE_LABEL["random"]}

assert set(VARIANTS) <= set(VARIANT_LABEL), "a trainer variant without a row label"
assert set(BUILTIN_CONTROLLERS) == set(BASELINE_LABEL), "a built-in controller without a row label"
