"""The folders of a run: where ``exaug run`` writes each output under the run manifest's ``out``.

This module is the one place that says it; the plan writes there and the readers of a finished run
(``exaug train RUN_MANIFEST``, ``exaug results``, the bench readers) look there::

    OUT/episodes/<dataset>.zarr              exaug.episodes/1
    OUT/depth/<dataset>/<estimator>.zarr     exaug.depth/1
    OUT/clouds/<dataset>/<estimator>.zarr    exaug.clouds/1
    OUT/shards/<camera>/<dataset>.zarr       exaug.shard/1
    OUT/truth/<camera>/<dataset>.zarr        exaug.shard/1 of true views (evaluation datasets)
    OUT/train/<policy>/                      the trainer's run folders
    OUT/eval/                                tables.md, tables.json, conditioning.png
    OUT/closed_loop/                         closed-loop trials; closed_loop/tables/ their tables
    OUT/pictures/                            contact sheets of the target cameras' shards
    OUT/_run.json                            which run manifest owns OUT

(A synthetic dataset's native-format files are wherever its dataset manifest's ``source`` says,
``OUT/raw/<dataset>/`` in the shipped run manifests; their ground truth is described in
:mod:`exaug.pipeline.truth`.)  The trainer knows none of this: it is handed shard paths.
"""

from __future__ import annotations

from pathlib import Path

EPISODES_DIR = "episodes"
DEPTH_DIR = "depth"
CLOUDS_DIR = "clouds"
SHARDS_DIR = "shards"
TRUE_VIEWS_DIR = "truth"
TRAIN_DIR = "train"
EVAL_DIR = "eval"
CLOSED_LOOP_DIR = "closed_loop"
PICTURES_DIR = "pictures"
#: In a run's out: which run manifest writes there (exaug run refuses another).
RUN_CLAIM = "_run.json"
#: Under ``OUT/closed_loop``: the closed-loop tables stage's folder; under ``OUT/eval`` and it: the table.
CLOSED_LOOP_TABLES_DIR = "tables"
TABLES_MD = "tables.md"


def episodes_path(out: str | Path, dataset: str) -> Path:
    """``OUT/episodes/<dataset>.zarr``: the episode store ingest writes for ``dataset``."""
    return Path(out) / EPISODES_DIR / f"{dataset}.zarr"


def depth_path(out: str | Path, dataset: str, estimator: str) -> Path:
    """``OUT/depth/<dataset>/<estimator>.zarr``."""
    return Path(out) / DEPTH_DIR / dataset / f"{estimator}.zarr"


def clouds_path(out: str | Path, dataset: str, estimator: str) -> Path:
    """``OUT/clouds/<dataset>/<estimator>.zarr``: the J_geo clouds of that depth."""
    return Path(out) / CLOUDS_DIR / dataset / f"{estimator}.zarr"


def shard_path(out: str | Path, camera: str, dataset: str) -> Path:
    """``OUT/shards/<camera>/<dataset>.zarr``: the shard of ``dataset`` rendered for ``camera``."""
    return Path(out) / SHARDS_DIR / camera / f"{dataset}.zarr"


def true_views_path(out: str | Path, camera: str, dataset: str) -> Path:
    """``OUT/truth/<camera>/<dataset>.zarr``: the true views of held-out ``dataset`` by ``camera``."""
    return Path(out) / TRUE_VIEWS_DIR / camera / f"{dataset}.zarr"


def train_path(out: str | Path, policy: str) -> Path:
    """``OUT/train/<policy>/``: a trainer's run folder."""
    return Path(out) / TRAIN_DIR / policy


def eval_dir(out: str | Path) -> Path:
    return Path(out) / EVAL_DIR


def closed_loop_dir(out: str | Path) -> Path:
    return Path(out) / CLOSED_LOOP_DIR


def pictures_dir(out: str | Path) -> Path:
    return Path(out) / PICTURES_DIR
