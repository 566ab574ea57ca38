"""``make bench``'s ingest figures: source files in each dataset's native layout, written for
timing (textured frames that compress like real ones), and the stage timed on them.

Kept apart from :mod:`exaug.stages.ingest` (the stage and its CLI): nothing here is used by a run.
"""

from __future__ import annotations

import os
import pickle
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.pipeline.executors import make_executor
from exaug.pipeline.manifests import (
    default_source_camera,
    default_source_robot,
    validate_camera,
    validate_robot,
)
from exaug.pipeline.runner import run_stage
from exaug.stages.ingest import stage_from_args
from exaug.stages.ingest_common import decode_rgb

#: Side [px] of the random blobs the bench textures are upsampled from: smooth like a real
#: scene, so JPEG and PNG sizes (and decode times) come out like a real frame's.
BLOB_PX = 48
#: Largest value of the grain added to the textures: mild sensor-like noise.
GRAIN = 4


def _write_bench_recon(root: Path, files: int, frames: int, size=(640, 480)) -> None:
    """RECON-layout files of ``frames`` textured 640x480 JPEGs (~30 KB each) for timing."""
    import cv2  # lazy: loads cv2
    import h5py  # lazy: loads h5py

    base = _bench_texture(size, 0)  # compresses like a RECON frame (~28 KB at quality 85)
    rel = root / "recon_release"
    rel.mkdir(parents=True, exist_ok=True)
    for f in range(files):
        jpegs = [cv2.imencode(".jpg", np.roll(base, 7 * k + f, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
                 for k in range(frames)]
        t = np.arange(frames) * 0.25
        with h5py.File(rel / f"jackal_2019-01-01-00-00-{f:02d}_0_r00.hdf5", "w") as h:
            h["images/rgb_left"] = np.array(jpegs, dtype=f"S{max(map(len, jpegs))}")
            h["jackal/position"] = np.stack([0.5 * t, np.zeros(frames), np.zeros(frames)], 1)
            h["jackal/yaw"] = np.zeros(frames)
            h["jackal/linear_velocity"] = np.full(frames, 0.5)
            h["jackal/angular_velocity"] = np.zeros(frames)
            h["commands/linear_velocity"] = np.full((frames, 1), 0.5)
            h["commands/angular_velocity"] = np.zeros((frames, 1))
            h["collision/any"] = np.zeros(frames, bool)


def _bench_texture(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Smooth blobs plus mild grain (H, W, 3) uint8: compresses like a real frame."""
    import cv2  # lazy: loads cv2

    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, (size[1] // BLOB_PX, size[0] // BLOB_PX, 3), dtype=np.uint8), size,
                      interpolation=cv2.INTER_CUBIC)
    return cv2.add(base, rng.integers(0, GRAIN, base.shape, dtype=np.uint8))


def _write_bench_gs(root: Path, files: int, frames: int) -> None:
    """GNM-layout trajectories of raw Theta S 1280x720 JPEGs (quality 90) for timing."""
    import cv2  # lazy: loads cv2

    base = _bench_texture((1280, 720), 1)
    for f in range(files):
        d = root / f"gs_bench_{f:02d}"
        d.mkdir(parents=True, exist_ok=True)
        for k in range(frames):
            ok, buf = cv2.imencode(".jpg", np.roll(base, 5 * k + f, axis=1), [cv2.IMWRITE_JPEG_QUALITY, 90])
            (d / f"{k}.jpg").write_bytes(buf.tobytes())
        x = 0.1 * np.arange(frames)  # 0.3 m/s at 3 Hz
        with open(d / "traj_data.pkl", "wb") as fh:
            pickle.dump({"position": np.stack([x, np.zeros(frames)], 1), "yaw": np.zeros(frames)}, fh)


def _write_bench_kitti(root: Path, files: int, frames: int) -> None:
    """KITTI odometry sequences of 1241x376 PNGs (level 1) for timing."""
    import cv2  # lazy: loads cv2

    from exaug.synth.writers import KITTI_00_CALIB  # lazy: loads cv2

    base = _bench_texture((1241, 376), 2)
    for f in range(files):
        seq = root / "sequences" / f"{f:02d}"
        (seq / "image_2").mkdir(parents=True, exist_ok=True)
        for k in range(frames):
            ok, buf = cv2.imencode(".png", np.roll(base, 9 * k + f, axis=1), [cv2.IMWRITE_PNG_COMPRESSION, 1])
            (seq / "image_2" / f"{k:06d}.png").write_bytes(buf.tobytes())
        (seq / "calib.txt").write_text("".join(f"{n}: " + " ".join(f"{v:.12e}" for v in KITTI_00_CALIB[n]) + "\n"
                                               for n in ("P0", "P1", "P2", "P3", "Tr")))
        (seq / "times.txt").write_text("".join(f"{0.1 * k:e}\n" for k in range(frames)))
        (root / "poses").mkdir(exist_ok=True)
        (root / "poses" / f"{f:02d}.txt").write_text(
            "".join(f"1 0 0 0 0 1 0 0 0 0 1 {0.8 * k:e}\n" for k in range(frames)))  # 8 m/s forward


def _time_stage(fmt: str, src: Path, out: Path, camera: dict, robot: dict, rate, workers: int):
    """(wall s, CPU s of this process and its finished children, report) of one ingest run."""
    def cpu():
        return sum(getattr(resource.getrusage(w), a) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
                   for a in ("ru_utime", "ru_stime"))

    stage = stage_from_args(fmt, src, out, camera, robot, rate)
    c0, t0 = cpu(), time.perf_counter()
    rep = run_stage(stage, make_executor(workers), progress=False).report
    return time.perf_counter() - t0, cpu() - c0, rep


def bench(frames: int = 150, files: int = 4, workers: int = 2) -> dict:
    """Ingest throughput, figures for ``make bench``.

    RECON 640x480 JPEG (~28 KB) -> 416x128: ``ingest_recon_decode_fps_per_worker``: frames /
    summed partition seconds (decode, checks, resize, cleaning: the per-frame work);
    ``ingest_recon_stage_fps_{1,N}w``: frames / wall clock of the whole stage on 1 and
    ``workers`` processes (worker start-up and the store write included);
    ``ingest_recon_finalize_ms_per_frame``: writing the episode store.  GS (raw Theta S
    1280x720 JPEG, front lens crop) and KITTI (1241x376 PNG): ``ingest_{gs,kitti}_stage_fps_Nw``
    on ``workers`` processes, ``frames // 2`` frames per source.  ``*_cpu_ms_per_frame``: CPU
    seconds (this process and its workers) per frame, a figure that holds on a loaded machine
    where wall clock does not.  The camera library (torch) is imported before timing: a
    one-time start-up, not per frame.
    """
    from exaug.pipeline import cameras  # noqa: F401 - warm the one-time import

    camera = {"model": "kannala_brandt", "width": 640, "height": 480, "fx": 270.0, "fy": 270.0, "cx": 320.0,
              "cy": 240.0, "mount": {"xyz": [0.45, 0.0, 0.95], "rpy": [0.0, 0.0, 0.0]}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _write_bench_recon(tmp / "src", files, frames)
        n = files * frames
        out = {"ingest_recon_frames": n}
        for wk in sorted({1, workers}):
            dt, cpu, rep = _time_stage("recon", tmp / "src", tmp / f"out{wk}.zarr", validate_camera(camera),
                                       validate_robot({"radius": 0.25, "v_max": 1.0, "w_max": 1.5}), 4.0, wk)
            out[f"ingest_recon_stage_fps_{wk}w"] = round(n / dt, 1)
            out[f"ingest_recon_cpu_ms_per_frame_{wk}w"] = round(1e3 * cpu / n, 2)
            if wk == 1:
                out["ingest_recon_decode_fps_per_worker"] = round(n / rep["timings"]["partitions_s"], 1)
                out["ingest_recon_finalize_ms_per_frame"] = round(1e3 * rep["timings"]["finalize_s"] / n, 2)
        small = max(2, frames // 2)
        for fmt, writer, rate in (("gs", _write_bench_gs, 3.0), ("kitti", _write_bench_kitti, None)):
            src = tmp / f"src_{fmt}"
            writer(src, 2, small)
            cam, robot = default_source_camera(fmt), default_source_robot(fmt)
            dt, cpu, rep = _time_stage(fmt, src, tmp / f"out_{fmt}.zarr", cam, robot, rate, workers)
            m = 2 * small
            out[f"ingest_{fmt}_frames"] = m
            out[f"ingest_{fmt}_stage_fps_{workers}w"] = round(m / dt, 1)
            out[f"ingest_{fmt}_cpu_ms_per_frame_{workers}w"] = round(1e3 * cpu / m, 2)
        out["load_average_1min"] = round(os.getloadavg()[0], 2)
        return out


def damage_bench(trials: int = 60, seed: int = 0) -> dict:
    """What ingest's strict decode catches of damage inside a JPEG's entropy-coded data, on a
    GS-size frame (the bench texture, 1280x720, quality 90; SOI, tables, SOS and EOI intact, so
    only the decoder can tell).  JPEG has no checksum: a change the decoder cannot notice passes.

    Per damage kind (``bitflip``: one bit; ``zero64`` / ``zero512``: a run of 64 / 512 bytes set
    to zero), ``trials`` positions drawn with ``seed``: ``ingest_damage_<kind>_caught`` the share
    refused (InputError), and of those not refused ``_missed_wrong_px_mean`` / ``_max`` the share
    of pixels more than 8 grey levels off the intact decode (the harm that passes).
    """
    import cv2  # lazy: loads cv2

    img = _bench_texture((1280, 720), 1)
    jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    ref = decode_rgb(jpeg, "jpeg", "bench.jpg", 0).astype(np.int16)
    sos = jpeg.index(b"\xff\xda")
    start, end = sos + 2 + int.from_bytes(jpeg[sos + 2:sos + 4], "big"), len(jpeg) - 2
    rng = np.random.default_rng(seed)
    out: dict = {"ingest_damage_trials": trials, "ingest_damage_jpeg_bytes": len(jpeg)}
    for kind, run in (("bitflip", 0), ("zero64", 64), ("zero512", 512)):
        caught, wrong = 0, []
        for _ in range(trials):
            b = bytearray(jpeg)
            if run == 0:
                i = int(rng.integers(start, end))
                b[i] ^= 1 << int(rng.integers(0, 8))
            else:
                i = int(rng.integers(start, end - run))
                b[i:i + run] = bytes(run)
            try:
                got = decode_rgb(bytes(b), "jpeg", "bench.jpg", 0, size=(1280, 720))
            except InputError:
                caught += 1
                continue
            wrong.append(float(np.mean(np.abs(got.astype(np.int16) - ref).max(axis=2) > 8)))
        out[f"ingest_damage_{kind}_caught"] = caught / trials
        out[f"ingest_damage_{kind}_missed_wrong_px_mean"] = float(np.mean(wrong)) if wrong else 0.0
        out[f"ingest_damage_{kind}_missed_wrong_px_max"] = float(np.max(wrong)) if wrong else 0.0
    return out
