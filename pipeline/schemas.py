"""Every store schema of the pipeline in one place: its name and version, its arrays, its attributes.

Writers (the stages) and readers (:mod:`exaug.pipeline.stores`, the trainer) both import
from here, so a column or an attribute is named once.  A schema name carries its
version (``exaug.shard/1``); a reader refuses any other (stores.py).

Layouts (N frames, E episodes, P cloud points; every store also has
``meta/episode_ends`` (E,) int64, cumulative)::

    exaug.episodes/1   data/rgb (N, H, W, 3) uint8, data/depth_true (N, H, W) float16 (synthetic
                       only), and the per-frame SERIES below
    exaug.depth/1      data/depth (N, H, W) float16 z-depth [m or the store's units]
    exaug.clouds/1     clouds/points (P, 3) float32, clouds/weights (P,) float32,
                       clouds/offsets (N+1,) int64, data/n_points (N,) int32
    exaug.shard/1      data/image, data/valid, the SERIES, data/episode, the clouds/ group
                       (documented for outside readers in stores.ShardStore)
"""

from __future__ import annotations

import numpy as np

EPISODES_SCHEMA = "exaug.episodes/1"
DEPTH_SCHEMA = "exaug.depth/1"
CLOUDS_SCHEMA = "exaug.clouds/1"
SHARD_SCHEMA = "exaug.shard/1"

#: Per-frame series of an episode store, copied unchanged into every shard:
#: name -> (dtype, trailing shape).  time [s]; pose [x, y, yaw] (m, rad, odometry frame);
#: vel measured [v, w] (m/s, rad/s); cmd commanded [v, w] (NaN: unknown); collision flag;
#: source_frame: the frame's index in its source file.
SERIES: dict[str, tuple[type, tuple[int, ...]]] = {
    "time": (np.float64, ()),
    "pose": (np.float64, (3,)),
    "vel": (np.float64, (2,)),
    "cmd": (np.float64, (2,)),
    "collision": (bool, ()),
    "source_frame": (np.int64, ()),
}

#: The ragged J_geo cloud arrays of clouds and shard stores (group ``clouds/``).
CLOUD_POINTS = "clouds/points"
CLOUD_WEIGHTS = "clouds/weights"
CLOUD_OFFSETS = "clouds/offsets"
#: Points per zarr chunk of the ragged cloud arrays (about one to a few frames), and per shard.
CLOUD_CHUNK_POINTS = 16384
CLOUD_SHARD_POINTS = 1 << 20

#: The robot body's collision height band above the local ground, [low, high] m (paper: the
#: cylinder starts h_min = 0.2 m up, so kerbs and grass do not collide, and is h_s = 0.45 m
#: tall).  The clouds stage records the band it used as the ``height_band`` attribute of its
#: clouds and of every shard; readers (the trainer, the evaluation) take it from there.
DEFAULT_HEIGHT_BAND = (0.2, 0.65)

# ----------------------------------------------------------------------------
# The J_geo clouds' coverage: the clouds stage cuts every frame's cloud at a radius, and the
# trainer asks for collision checks at waypoints up to a goal N_p frames ahead, for robots up to
# its largest r_s.  Both sides compute that reach here, from the same parameters.

#: N_p per dataset format (paper, Sec. V-A): pairs (I_c, I_g) at most 12 frames apart for GS and
#: RECON, 2 for KITTI (GNM-format data like GS).  A dataset manifest's pair_window overrides it.
DEFAULT_PAIR_WINDOW = {"gs": 12, "recon": 12, "kitti": 2, "gnm": 12}
#: The largest robot radius r_s the trainer samples (paper: r_s uniform in [0, 1] m), m.
MAX_ROBOT_RADIUS = 1.0
#: Floor of a store's v_max [m/s]: a store of a robot that never moved still gets a finite step.
MIN_V_MAX = 1e-3


def pair_window(attrs: dict) -> int | None:
    """N_p of a store: its ``pair_window`` attribute, else the default of its format, else of its
    dataset's name (a shard of GS data in another format; None: unknown).  The one fallback: the
    clouds stage sizes its clouds with it and the trainer pairs frames with it."""
    pw = (attrs.get("pair_window") or DEFAULT_PAIR_WINDOW.get(str(attrs.get("format")))
          or DEFAULT_PAIR_WINDOW.get(str(attrs.get("dataset"))))
    return int(pw) if pw else None


def trainer_v_max(robot_v_max: float | None, vel) -> float:
    """The speed limit the trainer scales a store's policy outputs by [m/s]: the robot's limit,
    raised to the fastest recorded speed (``vel`` (N, 2) [v, w]) where the recording exceeds it,
    so every goal the recording reached is reachable."""
    vel = np.asarray(vel, np.float64).reshape(-1, 2)
    fastest = float(np.nanmax(np.abs(vel[:, 0]))) if len(vel) else 0.0
    return max(float(robot_v_max or 0.0), fastest, MIN_V_MAX)


def jgeo_reach(pair_window: int, v_max: float, rate: float, max_robot_radius: float = MAX_ROBOT_RADIUS) -> float:
    """The cloud radius [m] that covers every collision check the trainer can ask for: the farthest
    waypoint (a goal ``pair_window`` frames ahead at ``v_max``, frames 1/``rate`` s apart) plus
    the largest robot radius."""
    return float(pair_window) * float(v_max) / float(rate) + float(max_robot_radius)


#: Attributes every reader of a shard may rely on (stores.ShardStore documents each).
SHARD_ATTRS = (
    "schema", "camera", "camera_name", "dataset", "format", "rate", "robot", "pair_window", "source_camera",
    "depth_estimator", "depth_metric", "depth_scale", "scale_source", "height_band", "cloud_radius", "cloud_reach",
    "method",
    "truth", "episodes", "inputs", "fingerprint", "fingerprints", "provenance",
)


def empty_series(name: str) -> np.ndarray:
    """A zero-frame array of series ``name`` with its dtype and trailing shape."""
    dtype, shape = SERIES[name]
    return np.zeros((0,) + shape, dtype)
