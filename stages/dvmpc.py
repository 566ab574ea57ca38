"""DVMPC inside a run: :class:`DVMPCStage`, the Table I[a] baseline trained like the other policies.

A run manifest's ``experiments.dvmpc`` (a mapping of :mod:`exaug.trainer.dvmpc.train` settings,
``{}`` for the defaults) adds it.  Like Imitation Learning it trains on the *source* views of
``experiments.table_a.imitation_datasets`` (the paper: raw GS images, "since sharing
heterogeneous data leads to worse performance"); the settings it does not give are taken from
``params.train`` where both trainers have them (image size, N_s, seed, held-out fraction,
loader workers), so DVMPC sees the same images as the policies it is compared with.

Output: ``OUT/train/dvmpc/`` (model.pt of kind dvmpc, metrics.jsonl, fidelity.json,
predictions.png, train.json).  The runner's resume: checkpoints live in the partition's state
folder, so a killed run continues in the phase it was in.
"""

from __future__ import annotations

import json
import shutil

from exaug.pipeline.runner import PartResult
from exaug.stages.policy import TrainStage

#: params.train keys that DVMPC inherits (same meaning in both trainers).
SHARED_TRAIN_KEYS = ("image_size", "n_steps", "seed", "holdout", "max_points", "workers")


def dvmpc_settings(dvmpc: dict, train: dict) -> dict:
    """experiments.dvmpc over the shared keys of params.train."""
    cfg = {k: train[k] for k in SHARED_TRAIN_KEYS if train.get(k) is not None}
    cfg.update(dvmpc or {})
    return cfg


class DVMPCStage(TrainStage):
    """``inputs``: ``shard:source/<dataset>`` -> source-view shard stores; ``config``: {"dvmpc": settings}."""

    version = "dvmpc-1"

    def _trainer_config(self) -> dict:
        cfg = dict(self.config["dvmpc"])
        cfg["name"] = self.out.name
        cfg.setdefault("device", self.device)
        cfg["shards"] = [{"path": str(inp.path)} for _, inp in sorted(self.inputs.items())]
        return cfg

    def process(self, key, work):
        from exaug.trainer.dvmpc.train import train_dvmpc  # lazy: loads cv2, numcodecs, torch, zarr

        run = train_dvmpc(self._trainer_config(), run_dir=self.state_dir(key), progress=True)
        for p in sorted(run.iterdir()):
            if p.name != "checkpoints":
                shutil.copy2(p, work / p.name)
        s = json.loads((work / "train.json").read_text())
        return PartResult(counts={"items_in": 1, "items_out": 1},
                          extra={"steps": s["steps"], "steps_per_s": s["steps_per_s"], "fidelity": s["fidelity"]})
