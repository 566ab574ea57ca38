"""A small stage used by the runner tests: each partition writes a block of numbers,
finalize streams them into one zarr store.  ``delay`` slows partitions down so a test
can kill a run mid-way.  Each partition also returns a small dict whose keys are not in
sorted order (like ingest's camera dicts): a resumed partition reads it back from its
_part.json with sorted keys, so the store's attributes show whether the writer is
canonical.  ``EXAUG_TOY_PIDS=DIR``: each partition first records its process id there
(a file named after it).  ``EXAUG_TOY_SIGBUS=KEY``: partition KEY touches a memory-mapped page
past its file's end, as a sparse map on a full disk does, and the kernel kills it with SIGBUS.
``EXAUG_TOY_ROWS=N``: each partition writes N numbers (default 100), to fill a small disk."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

from exaug.pipeline.manifests import Field
from exaug.pipeline.runner import Input, PartResult, Stage, run_stage
from exaug.pipeline.stores import StoreWriter

SCHEMA = "exaug.toy/1"


class ToyStage(Stage):
    name = "toy"
    version = "1"
    PARAMS = {"n_parts": Field("int", default=6), "scale": Field("float", default=1.0)}

    def partitions(self):
        return [f"part-{i:03d}" for i in range(self.params["n_parts"])]

    def process(self, key, work):
        i = int(key.split("-")[1])
        pids = os.environ.get("EXAUG_TOY_PIDS")
        if pids:
            (Path(pids) / str(os.getpid())).touch()
        # Not a param: a slow run must have the same fingerprint as a fast one.
        time.sleep(float(os.environ.get("EXAUG_TOY_DELAY", "0")))
        if os.environ.get("EXAUG_TOY_SIGBUS") == key:
            import mmap

            with open(work / "map.bin", "w+b") as f:
                f.truncate(2 * mmap.PAGESIZE)
                m = mmap.mmap(f.fileno(), 2 * mmap.PAGESIZE)
                f.truncate(0)  # the map outlives its file's pages
                m[mmap.PAGESIZE] = 1  # SIGBUS
        base = 0.0
        src = self.inputs.get("upstream")
        if src is not None:
            base = float((Path(src.path) / "total.txt").read_text())
        n = int(os.environ.get("EXAUG_TOY_ROWS", "100"))
        rows = (np.arange(n, dtype=np.float64) + i * n) * self.params["scale"] + base
        np.save(work / "rows.npy", rows)
        return PartResult(counts={"frames_in": n, "frames_out": n},
                          extra={"info": {"z_last": i, "a_first": {"y": i, "b": 2 * i}}})

    def finalize(self, results, parts, final):
        n = sum(r.counts["frames_out"] for r in results.values())
        w = StoreWriter(final, SCHEMA, attrs={"fingerprint": self.fingerprint(),
                                              "parts": [r.extra.get("info") for r in results.values()]})
        ap = w.appender("data/x", (n,), np.float64, shard_frames=64)
        total = 0.0
        for k in results:
            rows = np.load(parts[k] / "rows.npy")
            ap.append(rows)
            total += float(rows.sum())
        w.write("meta/episode_ends", np.array([n], dtype=np.int64))
        w.close()
        (final / "total.txt").write_text(repr(total))
        return {}


def chain(root: Path, scale: float = 1.0, n_parts: int = 6):
    a = ToyStage(root / "a.zarr", params={"scale": scale, "n_parts": n_parts})
    b = ToyStage(root / "b.zarr", inputs={"upstream": Input(root / "a.zarr", producer=a)},
                 params={"n_parts": 3})
    return a, b


if __name__ == "__main__":  # used by the kill-and-resume and orphan tests: toy_stage.py ROOT [WORKERS]
    from exaug.pipeline.executors import make_executor

    root = Path(sys.argv[1])
    executor = make_executor(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    a, b = chain(root)
    run_stage(a, executor, progress=False)
    run_stage(b, executor, progress=False)
