"""``exaug synth``: generate a mini dataset in a source dataset's native format, with truth.

One partition per episode: it builds the episode's world, drives the recording robot
through it, renders every frame through the source camera, and writes the native files
plus ``_truth/<id>/`` into its work folder under their final relative paths.  Finalize
links them into the output folder and writes ``_truth/truth.json``.

    exaug synth --dataset {gs,recon,kitti} --out DIR [--seed 0 --episodes 2 --frames 40 --workers N]
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import time
from pathlib import Path

import click

from exaug.pipeline.cliutil import handle_errors, overwrite_option, workers_option
from exaug.pipeline.errors import StageError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import (
    Field,
    ManifestError,
    default_source_camera,
    default_source_robot,
    load_camera,
    load_robot,
    validate_camera,
    validate_robot,
)
from exaug.pipeline.runner import PART_REPORT, PartResult, Stage, run_stage, summary_table
from exaug.pipeline.truth import TRUTH_DIR, TRUTH_INDEX
from exaug.synth.generators import KIND_DEFAULTS, generate, world_params
from exaug.synth.world import RayGrid

KINDS = ("gs", "recon", "kitti")


class SynthStage(Stage):
    """Generates ``config["episodes"]`` episodes of ``config["frames"]`` frames of a synthetic dataset.

    config: {"dataset": "gs"|"recon"|"kitti", "seed": int, "episodes": int, "frames": int,
    optional "camera": camera dict (default: the dataset's source camera manifest),
    optional "robot": robot dict (default: its robot manifest), optional "clutter": obstacles per
    10 m placed beside the recorded route (synth.generators.world_params; 0 or absent: none)}.
    params: ``stereo`` (RECON: also render ``images/rgb_right``), ``velodyne`` (KITTI: write
    ``velodyne/*.bin``).
    """

    name = "synth"
    version = "1"
    PARAMS = {
        "stereo": Field("bool", default=True),
        "velodyne": Field("bool", default=True),
    }

    def __init__(self, out, inputs=None, params=None, config=None, label=None):
        config = dict(config or {})
        kind = config.get("dataset")
        if kind not in KINDS:
            raise ManifestError(None, "synth.dataset", f"expected one of {', '.join(KINDS)}, got {kind!r}")
        for k, default in (("seed", 0), ("episodes", 2), ("frames", 40)):
            v = config.get(k, default)
            if isinstance(v, bool) or not isinstance(v, int) or (k != "seed" and v <= 0) or v < 0:
                raise ManifestError(None, f"synth.{k}", f"expected a {'non-negative' if k == 'seed' else 'positive'} "
                                    f"integer, got {v!r}")
            config[k] = v
        if kind == "kitti" and config["episodes"] > 100:
            raise ManifestError(None, "synth.episodes", "expected at most 100 KITTI sequences (00-99)")
        clutter = config.pop("clutter", 0.0) or 0.0
        if isinstance(clutter, bool) or not isinstance(clutter, (int, float)) or clutter < 0:
            raise ManifestError(None, "synth.clutter", f"expected a number >= 0 (obstacles per 10 m), got {clutter!r}")
        if clutter:  # absent when 0: the fingerprint (and every byte) of a world without the knob
            config["clutter"] = float(clutter)
        if config["frames"] < 2:
            raise ManifestError(None, "synth.frames", f"expected at least 2 frames, got {config['frames']}")
        # Resolve the camera and robot now, so they are part of the fingerprint.
        config["camera"] = validate_camera(config["camera"]) if config.get("camera") else default_source_camera(kind)
        config["robot"] = validate_robot(config["robot"]) if config.get("robot") else default_source_robot(kind)
        super().__init__(out, inputs, params, config, label)

    def partitions(self) -> list[str]:
        return [f"episode-{e:04d}" for e in range(self.config["episodes"])]

    def camera_grids(self) -> dict:
        """The cameras' pixel rays as numpy (:func:`exaug.synth.writers.camera_grids`), built once.

        Pickling the stage for a worker builds them here in the parent, so the workers render
        without importing torch (seconds of start-up per process on a small machine).
        """
        if getattr(self, "_camera_grids", None) is None:
            from exaug.synth.writers import camera_grids  # lazy: loads cv2

            self._camera_grids = camera_grids(self.config["dataset"], self.config["camera"], self.params["stereo"])
        return self._camera_grids

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_camera_grids"] = self.camera_grids()
        return d

    def __setstate__(self, d):
        self.__dict__.update(d)

    def process(self, key: str, work: Path) -> PartResult:
        from exaug.synth.writers import write_episode  # lazy: loads cv2

        episode = int(key.split("-")[1])
        c = self.config
        t0 = time.perf_counter()
        meta = write_episode(c["dataset"], c["seed"], episode, c["frames"], c["camera"], c["robot"], work,
                             stereo=self.params["stereo"], velodyne=self.params["velodyne"], grids=self.camera_grids(),
                             clutter=c.get("clutter", 0.0))
        dt = time.perf_counter() - t0
        return PartResult(counts={"frames_in": 0, "frames_out": meta["frames"], "rays": meta["rays"]},
                          extra={"episode": {k: meta[k] for k in ("id", "source", "frames")},
                                 "world": meta["world"], "rays_per_s": round(meta["rays"] / max(dt, 1e-9))})

    def finalize(self, results, parts, final: Path) -> dict:
        episodes = []
        for key in self.partitions():
            _link_tree(parts[key], final)
            episodes.append(results[key].extra["episode"])
        c = self.config
        truth = {"dataset": c["dataset"], "seed": c["seed"], "camera": c["camera"], "robot": c["robot"],
                 "rate": _rate(c["dataset"]), "episodes": episodes,
                 "depth": "z-depth float16 m at native resolution, NaN = no hit or z <= 0; dual fisheye: "
                          "each pixel along its own lens's axis (front = the camera's optical frame)",
                 "notes": _notes(c["dataset"], self.params)}
        if c["dataset"] == "recon" and self.params["stereo"]:
            from exaug.synth.writers import _right_camera  # lazy: loads cv2

            truth["camera_right"] = _right_camera(c["camera"])
        (final / TRUTH_DIR).mkdir(exist_ok=True)
        (final / TRUTH_DIR / TRUTH_INDEX).write_text(json.dumps(truth, indent=1, sort_keys=True))
        return {"episodes": [e["id"] for e in episodes]}


def _rate(kind: str) -> float:
    return KIND_DEFAULTS[kind]["rate"]


def _notes(kind: str, params: dict) -> dict:
    if kind == "recon":
        return {"lidar": "ranges m at angles i deg CCW from forward, 0.40 m above ground, inf = no return",
                "thermal": "proxy: brightness of a 32x32 view mapped to 10-35 degC",
                "rgb_right": "same lens 0.10 m to the right" if params["stereo"] else "not written"}
    if kind == "kitti":
        return {"base": "the car base sits on the road under camera 0; poses/XX.txt is cam0",
                "velodyne": "64 beams +2..-24.8 deg x 1024 azimuths, frame of calib Tr" if params["velodyne"]
                else "not written"}
    return {"images": "raw dual-fisheye 1280x720, lens circles at (310, 321) and (971, 321)"}


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link (or copy) every file of ``src`` into ``dst`` at the same relative path."""
    for root, dirs, files in os.walk(src):
        dirs.sort()
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for name in sorted(files):
            if rel == Path(".") and name == PART_REPORT:
                continue
            s, d = Path(root) / name, dst / rel / name
            if d.exists():
                raise StageError(f"synth: two episodes wrote the same file {rel / name}")
            try:
                os.link(s, d)
            except OSError:
                shutil.copy2(s, d)


# ----------------------------------------------------------------------------- CLI


@click.command("synth")
@click.option("--dataset", type=click.Choice(KINDS), required=True, help="Which source dataset to imitate.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True, help="Output dataset folder.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--episodes", type=click.IntRange(min=1), default=2, show_default=True)
@click.option("--frames", type=click.IntRange(min=2), default=40, show_default=True, help="Frames per episode.")
@click.option("--camera", type=click.Path(dir_okay=False), default=None,
              help="Source camera manifest (default: the dataset's, e.g. manifests/cameras/theta_s_raw.yaml).")
@click.option("--robot", type=click.Path(dir_okay=False), default=None, help="Robot manifest (default: the dataset's).")
@click.option("--clutter", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="Obstacles per 10 m of route placed beside it (clutter near the path).")
@click.option("--no-stereo", is_flag=True, help="RECON: do not render images/rgb_right.")
@click.option("--no-velodyne", is_flag=True, help="KITTI: do not write velodyne scans.")
@workers_option
@overwrite_option
@handle_errors
def synth_cmd(dataset, out, seed, episodes, frames, camera, robot, clutter, no_stereo, no_velodyne, workers,
              overwrite):
    """Generate a synthetic dataset in DATASET's native format into OUT, with ground truth in OUT/_truth."""
    config = {"dataset": dataset, "seed": seed, "episodes": episodes, "frames": frames, "clutter": clutter}
    if camera:
        config["camera"] = load_camera(camera)
    if robot:
        config["robot"] = load_robot(robot)
    stage = SynthStage(Path(out), params={"stereo": not no_stereo, "velodyne": not no_velodyne}, config=config,
                       label=f"synth:{dataset}")
    outcome = run_stage(stage, make_executor(workers), overwrite=overwrite)
    click.echo(summary_table([outcome]))
    click.echo(f"dataset: {stage.out}\ntruth:   {stage.out / TRUTH_DIR}")


# ----------------------------------------------------------------------------- bench


def bench() -> dict:
    """Ray-cast throughput of the synth worlds (rays/s, median of 3), one full KITTI frame's time, and
    the CPU seconds of one frame of each kind."""
    import numpy as np

    from exaug.pipeline.cameras import Camera  # lazy: loads torch

    figures = {}
    world, dr = generate("kitti", 0, 0, world_params("kitti", 10))
    cam = Camera.from_manifest(default_source_camera("kitti"))
    world.render(cam, dr.pose[0])  # warm: scenes and ray grids
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500_000, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([0.0, 0.0, 1.65], np.float32)
    rates, frames = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        world.cast(o, d)
        rates.append(len(d) / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        world.render(cam, dr.pose[5])
        frames.append(time.perf_counter() - t0)
    figures["synth_rays_per_s"] = round(statistics.median(rates))
    figures["synth_kitti_frame_s"] = round(statistics.median(frames), 4)
    figures["synth_rendered_rays_per_s"] = round(int(cam.valid_mask().sum()) / statistics.median(frames))
    # CPU seconds of one rendered frame (ray cast + texturing + shading) of each kind through its
    # source camera: holds on a loaded machine, where wall clock does not.
    for kind in KINDS:
        w, drv = (world, dr) if kind == "kitti" else generate(kind, 0, 0, world_params(kind, 10))
        grid = RayGrid.of(Camera.from_manifest(default_source_camera(kind)))
        poses = [(float(p[0]), float(p[1]), float(w.ground_z(p[:2])), float(p[2])) for p in drv.pose[3:6]]
        w.render(grid, poses[0])  # warm the scene
        cpu = []
        for pose in poses:
            c0 = time.process_time()
            w.render(grid, pose)
            cpu.append(time.process_time() - c0)
        figures[f"synth_{kind}_frame_cpu_s"] = round(statistics.median(cpu), 4)
        figures[f"synth_{kind}_rays_per_cpu_s"] = round(grid.n_valid / statistics.median(cpu))
    return figures
