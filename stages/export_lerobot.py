"""The pieces of ``exaug export --format lerobot``: a LeRobot v3.0 dataset written with pyarrow alone.

The layout is the one lerobot's own writer (``LeRobotDataset.create(..., use_videos=False)``)
produces, read from lerobot 0.7.1 (``lerobot/datasets/{utils,io_utils,feature_utils,
compute_stats}.py``)::

    DIR/data/chunk-000/file-000.parquet   one row per frame, one row group per episode, snappy;
                                          whole episodes per file, a new file past 100 MB
    DIR/meta/info.json                    codebase_version v3.0, integer fps, features, totals
    DIR/meta/stats.json                   per feature: min, max, mean, std, count, q01 ... q99
    DIR/meta/tasks.parquet                task_index, task (the task is the pandas index)
    DIR/meta/episodes/chunk-000/file-000.parquet   per episode: its rows, data file, stats/<key>/<stat>
    DIR/meta/exaug.json                   the shard's attributes (as the other exports' info.json)

LeRobot stores only 1- or 3-channel images, keeps no ragged arrays and wants an integer fps,
so the valid mask is a bool (h, w) feature, each cloud is padded to one size with its count
beside it (as the webdataset export does), and the rate is rounded (:func:`lerobot_fps`).
"""

from __future__ import annotations

import json
import math

import numpy as np

from exaug.pipeline.errors import StageError, StoreError

CODEBASE_VERSION = "v3.0"
#: lerobot's DEFAULT_CHUNK_SIZE (files per chunk folder), DEFAULT_DATA_FILE_SIZE_IN_MB and
#: DEFAULT_VIDEO_FILE_SIZE_IN_MB, written into info.json as lerobot writes them.
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
#: lerobot's DEFAULT_QUANTILES, named q01 ... q99 in the stats.
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: lerobot's default ``tolerance_s``: the rounded fps may drift from the true rate by at most
#: this much over the longest episode (KITTI's 9.999999999999991 Hz drifts by 1e-12 s).
FPS_TOLERANCE_S = 1e-4

IMAGE = "observation.image"
#: The features, in column order.  ``exaug.*`` keys carry what only exaug's trainer uses: lerobot
#: policies take every ``observation.*`` key as an input and ``action*`` as the output
#: (lerobot's dataset_to_policy_features), so these keep out of both.
DEFAULT_KEYS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
#: Features without stats: per-pixel or per-point arrays (lerobot's own writer gives a
#: (h, w) mask nonsense stats over one axis; padded cloud rows are not data).
NO_STATS = ("exaug.valid", "exaug.cloud")


def need_pyarrow():
    try:
        import pyarrow  # optional: the lerobot extra
        import pyarrow.parquet  # noqa: F401
    except ImportError as e:
        raise StageError("exaug export --format lerobot needs pyarrow (parquet's reference writer): "
                         "pip install 'exaug[lerobot]' (make setup installs it)") from e
    return pyarrow


def lerobot_fps(rate, store, longest_episode: int) -> int:
    """The integer fps LeRobot requires, from the shard's ``rate`` (Hz).

    The rate is rounded; a rate whose frames would drift from ``frame_index / fps`` by more than
    lerobot's default ``tolerance_s`` (1e-4 s) over the longest episode is refused, naming the
    shard and the rate (the true rate is kept in info.json: ``features.timestamp.info.rate_hz``)."""
    try:
        r = float(rate)
    except (TypeError, ValueError):
        r = float("nan")
    if not math.isfinite(r) or r <= 0:
        raise StoreError(f"{store}: attribute 'rate': {rate!r}: LeRobot needs a positive frame rate")
    fps = int(round(r))
    drift = max(longest_episode - 1, 1) * abs(1.0 / max(fps, 1) - 1.0 / r)
    if fps < 1 or drift > FPS_TOLERANCE_S:
        raise StoreError(f"{store}: attribute 'rate': {r!r} Hz is not an integer frame rate: LeRobot's fps is an "
                         f"integer, and {max(fps, 1)} fps would drift {drift:.3g} s from the recorded rate over "
                         f"the longest episode ({longest_episode} frames; at most {FPS_TOLERANCE_S:g} s)")
    return fps


def task_text(dataset: str, camera: str) -> str:
    """The one task of an export (lerobot's language-conditioned policies read it as a prompt)."""
    return f"navigate: {dataset} dataset seen by the {camera} camera"


def features(h: int, w: int, cloud_points: int, camera: dict | None, camera_name: str, robot: dict,
             rate: float) -> dict:
    """info.json's ``features``: lerobot's feature dicts (dtype, shape, names), with exaug's facts in
    the ``info`` dict lerobot keeps per feature (as it keeps a video's codec there)."""
    robot_facts = {k: robot[k] for k in ("name", "radius", "v_max", "w_max") if k in robot}
    return {
        IMAGE: {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"],
                "info": {"camera_name": camera_name, "camera": camera}},
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "yaw"]},
        "action": {"dtype": "float32", "shape": [2], "names": ["v", "w"],
                   "info": {"source": "measured velocity (the shard's vel: recorded, or differenced poses); "
                                      "m/s, rad/s", "robot": robot_facts}},
        "exaug.cmd": {"dtype": "float32", "shape": [2], "names": ["v", "w"],
                      "info": {"source": "commanded velocity; 0 where exaug.cmd_known is false"}},
        "exaug.cmd_known": {"dtype": "bool", "shape": [1], "names": None},
        "exaug.valid": {"dtype": "bool", "shape": [h, w], "names": ["height", "width"],
                        "info": {"source": "the pixels of observation.image that received colour"}},
        "exaug.cloud": {"dtype": "float32", "shape": [cloud_points, 4], "names": ["point", "x_y_z_weight"],
                        "info": {"source": "J_geo cloud in the frame's robot frame [x, y, z] m and area weight "
                                           "m^2; rows >= exaug.cloud_n are zeros"}},
        "exaug.cloud_n": {"dtype": "int64", "shape": [1], "names": None},
        "exaug.collision": {"dtype": "bool", "shape": [1], "names": None},
        "exaug.source_frame": {"dtype": "int64", "shape": [1], "names": None},
        # lerobot loads every scalar as a torch default float (float32), so the shard's absolute
        # times (1.5e9 s for a Unix clock) would lose seconds: the episode-relative time only
        "timestamp": {"dtype": "float32", "shape": [1], "names": None,
                      "info": {"source": "the shard's time since the episode's first frame, s",
                               "rate_hz": rate}},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }


def frame_bytes(h: int, w: int, cloud_points: int) -> int:
    """An upper bound of one frame's bytes in a data file (image raw, mask a byte a pixel): whole
    episodes go into a file while their sum stays under DATA_FILE_MB."""
    return h * w * 4 + cloud_points * 16 + 256


def file_groups(episode_lengths, per_frame: int, limit_mb: float | None = None) -> list[tuple[int, int]]:
    """Episodes [e0, e1) of each data file: whole episodes, a new file when the next would pass the
    limit (DATA_FILE_MB; an episode larger than the limit gets a file of its own)."""
    limit = (DATA_FILE_MB if limit_mb is None else limit_mb) * 1024 * 1024
    groups, start, size = [], 0, 0
    for e, n in enumerate(episode_lengths):
        b = int(n) * per_frame
        if e > start and size + b > limit:
            groups.append((start, e))
            start, size = e, 0
        size += b
    if len(episode_lengths):
        groups.append((start, len(episode_lengths)))
    return groups


def file_path(template: str, number: int) -> str:
    return template.format(chunk_index=number // CHUNKS_SIZE, file_index=number % CHUNKS_SIZE)


# ---------------------------------------------------------------------------- parquet

def _hf_type(ft: dict) -> dict:
    """The ``datasets`` feature a lerobot feature becomes (lerobot's get_hf_features_from_features),
    as ``datasets`` records it in the parquet schema's ``huggingface`` metadata."""
    shape = list(ft["shape"])
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    if shape == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": shape[0], "_type": "List"}
    return {"shape": shape, "dtype": ft["dtype"], "_type": f"Array{len(shape)}D"}


_ARROW = {"float32": "float32", "float64": "float64", "int64": "int64", "bool": "bool_"}


def schema(feats: dict):
    """The data files' arrow schema: what ``datasets`` writes for these features (an image is
    struct<bytes, path>, a fixed vector fixed_size_list, a 2-D array list<list> tagged as
    datasets' Array2D extension), with the ``huggingface`` schema metadata."""
    pa = need_pyarrow()
    fields = []
    for key, ft in feats.items():
        shape = list(ft["shape"])
        if ft["dtype"] == "image":
            fields.append(pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
            continue
        t = getattr(pa, _ARROW[ft["dtype"]])()
        if shape == [1]:
            fields.append(pa.field(key, t))
        elif len(shape) == 1:
            fields.append(pa.field(key, pa.list_(t, shape[0])))
        elif len(shape) == 2:
            meta = {"ARROW:extension:name": "datasets.features.features.Array2DExtensionType",
                    "ARROW:extension:metadata": json.dumps([shape, ft["dtype"]])}
            fields.append(pa.field(key, pa.list_(pa.list_(t)), metadata=meta))
        else:
            raise ValueError(f"{key}: shape {shape}")
    hf = {"info": {"features": {k: _hf_type(ft) for k, ft in feats.items()}}}
    return pa.schema(fields, metadata={"huggingface": json.dumps(hf)})


def _column(pa, ft: dict, values, typ):
    """One column of ``len(values)`` rows from a numpy array of shape (n, *ft['shape'])."""
    shape = list(ft["shape"])
    v = np.ascontiguousarray(values)
    n = v.shape[0]
    if shape == [1]:
        return pa.array(v.reshape(n), type=typ)
    flat = pa.array(v.reshape(-1), type=typ.value_type if len(shape) == 1 else typ.value_type.value_type)
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    rows, cols = shape
    inner = pa.ListArray.from_arrays(pa.array(np.arange(0, n * rows * cols + 1, cols, dtype=np.int32)), flat)
    return pa.ListArray.from_arrays(pa.array(np.arange(0, n * rows + 1, rows, dtype=np.int32)), inner)


def episode_table(sch, feats: dict, columns: dict):
    """An arrow table of one episode: ``columns`` maps each feature to a numpy array of its rows
    (the image to a list of PNG bytes)."""
    pa = need_pyarrow()
    arrays = []
    for f in sch:
        ft = feats[f.name]
        if ft["dtype"] == "image":
            pngs = columns[f.name]
            arrays.append(pa.StructArray.from_arrays(
                [pa.array(pngs, pa.binary()), pa.nulls(len(pngs), pa.string())], fields=list(f.type)))
        else:
            arrays.append(_column(pa, ft, columns[f.name], f.type))
    return pa.Table.from_arrays(arrays, schema=sch)


def parquet_writer(path, sch):
    """lerobot's data-file writer settings (io_utils.write_table_one_row_group_per_episode)."""
    import pyarrow.parquet as pq  # optional: the lerobot extra

    return pq.ParquetWriter(str(path), sch, compression="snappy", use_dictionary=True)


def write_episodes(path, rows: list[dict]) -> None:
    """meta/episodes/...parquet: one row per episode, the columns lerobot's writer gives them."""
    pa = need_pyarrow()
    import pyarrow.parquet as pq  # optional: the lerobot extra

    cols: dict[str, list] = {}
    for r in rows:
        for k in r:
            cols.setdefault(k, [])
    for k in cols:
        cols[k] = [r[k] for r in rows]
    table = pa.table({k: pa.array(v, type=_episode_type(pa, k, v)) for k, v in cols.items()})
    pq.write_table(table, str(path), compression="snappy")


def _episode_type(pa, key: str, values: list):
    if key == "tasks":
        return pa.list_(pa.string())
    if key.startswith("stats/"):
        if key.endswith("/count"):
            return pa.list_(pa.int64())
        depth = 0
        v = values[0]
        while isinstance(v, list):
            depth, v = depth + 1, v[0]
        t = pa.float64()
        for _ in range(depth):
            t = pa.list_(t)
        return t
    return pa.int64()


def write_tasks(path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes lerobot's DataFrame (task_index, indexed by task): the
    pandas metadata makes ``pd.read_parquet`` give the task strings as the index, which lerobot
    looks the task up in (``tasks.iloc[task_index].name``)."""
    pa = need_pyarrow()
    import pyarrow.parquet as pq  # optional: the lerobot extra

    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
    }
    sch = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                    metadata={"pandas": json.dumps(pandas_meta)})
    table = pa.Table.from_arrays([pa.array(np.arange(len(tasks), dtype=np.int64)), pa.array(tasks, pa.string())],
                                 schema=sch)
    pq.write_table(table, str(path), compression="snappy")


# ---------------------------------------------------------------------------- stats

def _quantile_keys():
    return [f"q{int(q * 100):02d}" for q in QUANTILES]


def vector_stats(values: np.ndarray) -> dict:
    """lerobot's stats of a (n,) or (n, d) feature over its n frames, exactly: min, max, mean, std
    (population, as numpy's), count [n], and the quantiles q01 ... q99 by linear interpolation
    (lerobot's writer estimates those from 5000-bin histograms).  Shapes as lerobot's: (d,), or
    (1,) for a scalar feature."""
    v = np.asarray(values, dtype=np.float64)
    v = v.reshape(len(v), -1)
    st = {"min": v.min(axis=0), "max": v.max(axis=0), "mean": v.mean(axis=0), "std": v.std(axis=0),
          "count": np.array([len(v)], np.int64)}
    for key, q in zip(_quantile_keys(), np.quantile(v, QUANTILES, axis=0)):
        st[key] = q
    return st


def channel_histograms(images: np.ndarray) -> np.ndarray:
    """(3, 256) int64: how many pixels of each channel have each value, over (n, h, w, 3) uint8."""
    return np.stack([np.bincount(images[..., c].reshape(-1), minlength=256) for c in range(3)]).astype(np.int64)


def _hist_quantile(counts: np.ndarray, q: float) -> float:
    """numpy's linear-interpolation quantile of the values 0..255 counted by ``counts``."""
    n = int(counts.sum())
    pos = q * (n - 1)
    lo, frac = int(math.floor(pos)), pos - math.floor(pos)
    cum = np.cumsum(counts)
    v_lo = int(np.searchsorted(cum, lo, side="right"))
    v_hi = int(np.searchsorted(cum, min(lo + 1, n - 1), side="right"))
    return v_lo + frac * (v_hi - v_lo)


def image_stats(hist: np.ndarray, n_frames: int) -> dict:
    """lerobot's image stats from channel histograms: per channel, shape (3, 1, 1), of the pixel
    values in [0, 1] (uint8 / 255), over every pixel of every frame (lerobot's writer samples
    frames and downsamples large images); count [frames]."""
    vals = np.arange(256, dtype=np.float64)
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *_quantile_keys())}
    for c in range(3):
        h = hist[c]
        n = h.sum()
        nz = np.nonzero(h)[0]
        mean = (vals * h).sum() / n
        out["min"].append(nz[0])
        out["max"].append(nz[-1])
        out["mean"].append(mean)
        out["std"].append(math.sqrt(((vals - mean) ** 2 * h).sum() / n))
        for key, q in zip(_quantile_keys(), QUANTILES):
            out[key].append(_hist_quantile(h, q))
    st = {k: np.asarray(v, np.float64).reshape(3, 1, 1) / 255.0 for k, v in out.items()}
    st["count"] = np.array([n_frames], np.int64)
    order = ("min", "max", "mean", "std", "count", *_quantile_keys())
    return {k: st[k] for k in order}


def stats_json(stats: dict) -> dict:
    return {key: {s: np.asarray(v).tolist() for s, v in st.items()} for key, st in stats.items()}
