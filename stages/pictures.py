"""Contact sheets of a run, so a user can look at what the pipeline made.

``PicturesStage`` writes one ``exaug inspect`` contact sheet per (target camera,
dataset) shard of a run into ``OUT/pictures/<camera>__<dataset>.png``: source frame,
depth, synthetic target view, true target view (synthetic worlds), J_geo cloud from
above.  The frame shown is the middle of the shard's first episode.  It is a stage
like any other, so a second ``make demo`` does not redraw unchanged pictures.
"""

from __future__ import annotations

import shutil

import cv2

from exaug.pipeline.errors import StageError
from exaug.pipeline.runner import PartResult, Stage
from exaug.stages.contact_sheet import contact_sheet


class PicturesStage(Stage):
    """inputs: ``<camera>__<dataset>`` -> shard stores; one partition (one PNG) per shard."""

    name = "pictures"
    version = "1"

    def partitions(self):
        return sorted(self.inputs)

    def process(self, key, work):
        from exaug.pipeline.stores import ShardStore  # lazy: loads numcodecs, zarr

        shard = ShardStore(self.inputs[key].path)
        a, b = shard.episode_bounds(0)
        sheet, info = contact_sheet(shard.path, (a + b) // 2)
        if not cv2.imwrite(str(work / f"{key}.png"), sheet[..., ::-1]):
            raise StageError(f"{work / key}.png: could not write the PNG")
        return PartResult(counts={"items_in": 1, "items_out": 1},
                          extra={k: v for k, v in info.items() if k != "shard"})

    def finalize(self, results, parts, final):
        for key, d in parts.items():
            shutil.move(str(d / f"{key}.png"), final / f"{key}.png")
        return {"pictures": {k: r.extra for k, r in results.items()}}
