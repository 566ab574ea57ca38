"""Every bad-input case of the ingest issue, in both --on-error modes.

fail: the stage stops with an InputError naming the file (and the frame), and no store appears.
skip: the bad frame (or the whole source) is dropped, the store is written, the report lists the
skip with its reason, and frames in = frames out + frames skipped for every source.
"""

from __future__ import annotations

import pickle

import h5py
import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fixtures_formats import KITTI_00_CX, KITTI_00_CY, KITTI_00_FX, write_gnm_traj, write_kitti, write_recon

from exaug.pipeline.errors import InputError
from exaug.pipeline.manifests import validate_camera, validate_robot
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import stage_from_args

ROBOT = validate_robot({"radius": 0.2, "v_max": 2.0, "w_max": 1.5})
CAR = validate_robot({"radius": 0.9, "v_max": 12.0, "w_max": 0.6})
KSIZE = (124, 38)
N = 8


def cam(w, h, model="kannala_brandt"):
    return validate_camera({"model": model, "width": w, "height": h, "fx": w * 0.4, "fy": w * 0.4, "cx": w / 2,
                            "cy": h / 2})


KCAM = validate_camera({"model": "pinhole", "width": KSIZE[0], "height": KSIZE[1], "fx": KITTI_00_FX,
                        "fy": KITTI_00_FX, "cx": KITTI_00_CX, "cy": KITTI_00_CY, "mount": {"xyz": [0, 0, 1.65]}})


def _rewrite_images(path, fn):
    with h5py.File(path, "a") as f:
        jpegs = [bytes(x) for x in f["images/rgb_left"][()]]
        jpegs = fn(jpegs)
        del f["images/rgb_left"]
        f["images/rgb_left"] = np.array(jpegs, dtype=f"S{max(map(len, jpegs))}")


def _edit_pkl(path, fn):
    d = pickle.loads(path.read_bytes())
    fn(d)
    path.write_bytes(pickle.dumps(d))


# Each case builds a dataset with one defect and says where the error must point:
# (format, camera, robot, rate, options, file substring, frame or None, whole source?, sources).


def recon_corrupt_jpeg(tmp):
    fx = write_recon(tmp, frames=N)
    _rewrite_images(fx["path"], lambda j: j[:3] + [b"\xff\xd8" + bytes(range(256)) * 4 + b"\xff\xd9"] + j[4:])
    return "recon", cam(80, 60), ROBOT, 4.0, {}, fx["path"].name, 3, False, 1


def recon_truncated_jpeg(tmp):
    fx = write_recon(tmp, frames=N)
    _rewrite_images(fx["path"], lambda j: j[:5] + [j[5][: len(j[5]) // 2]] + j[6:])
    return "recon", cam(80, 60), ROBOT, 4.0, {}, fx["path"].name, 5, False, 1


def gnm_truncated_jpeg(tmp):
    t = write_gnm_traj(tmp, "t0", frames=N)
    p = t["dir"] / "5.jpg"
    p.write_bytes(p.read_bytes()[:200])
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "5.jpg", 5, False, 1


def kitti_truncated_png(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    p = fx["seq_dir"] / "image_2" / "000004.png"
    p.write_bytes(p.read_bytes()[:300])
    return "kitti", KCAM, CAR, None, {}, "000004.png", 4, False, 1


def kitti_corrupt_png(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    p = fx["seq_dir"] / "image_2" / "000002.png"
    b = bytearray(p.read_bytes())
    for i in range(60, len(b) - 40, 7):  # scramble the compressed data, keep signature and IEND
        b[i] ^= 0x5A
    p.write_bytes(bytes(b))
    return "kitti", KCAM, CAR, None, {}, "000002.png", 2, False, 1


def kitti_pose_line_wrong_count(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    lines = fx["pose_file"].read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:11])
    fx["pose_file"].write_text("\n".join(lines) + "\n")
    return "kitti", KCAM, CAR, None, {}, "00.txt", 3, False, 1


def recon_nan_odometry(tmp):
    fx = write_recon(tmp, frames=N)
    with h5py.File(fx["path"], "a") as f:
        pos = f["jackal/position"][()]
        pos[4, 0] = np.nan
        f["jackal/position"][...] = pos
    return "recon", cam(80, 60), ROBOT, 4.0, {}, fx["path"].name, 4, False, 1


def gnm_inf_yaw(tmp):
    t = write_gnm_traj(tmp, "t0", frames=N)

    def f(d):
        d["yaw"][2] = np.inf

    _edit_pkl(t["dir"] / "traj_data.pkl", f)
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "traj_data.pkl", 2, False, 1


def kitti_image_count_ne_pose_count(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    lines = fx["pose_file"].read_text().splitlines()
    fx["pose_file"].write_text("\n".join(lines[:-1]) + "\n")
    return "kitti", KCAM, CAR, None, {}, "00.txt", None, True, 1


def gnm_image_count_ne_pose_count(tmp):
    write_gnm_traj(tmp, "t0", frames=N)
    t = write_gnm_traj(tmp, "t1", frames=N)
    (t["dir"] / f"{N}.jpg").write_bytes((t["dir"] / "0.jpg").read_bytes())
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "t1", None, True, 2


def kitti_missing_calib(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    (fx["seq_dir"] / "calib.txt").unlink()
    return "kitti", KCAM, CAR, None, {}, "calib.txt", None, True, 1


def kitti_missing_times(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    (fx["seq_dir"] / "times.txt").unlink()
    return "kitti", KCAM, CAR, None, {}, "times.txt", None, True, 1


def kitti_sequence_without_poses(tmp):
    write_kitti(tmp, seq="00", frames=N, size=KSIZE)
    write_kitti(tmp, seq="12", frames=N, size=KSIZE, with_poses=False)
    return "kitti", KCAM, CAR, None, {"sequences": ["00", "12"]}, "12.txt", None, True, 2


def gnm_empty_trajectory(tmp):
    write_gnm_traj(tmp, "t0", frames=N)
    (tmp / "t_empty").mkdir()
    (tmp / "t_empty" / "traj_data.pkl").write_bytes(pickle.dumps({"position": np.zeros((0, 2)),
                                                                  "yaw": np.zeros(0)}))
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "t_empty", None, True, 2


def kitti_non_monotonic_times(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    t = fx["time"].copy()
    t[5] = t[4] - 0.05
    (fx["seq_dir"] / "times.txt").write_text("".join(f"{v:e}\n" for v in t))
    return "kitti", KCAM, CAR, None, {}, "times.txt", 5, False, 1


def recon_truncated_hdf5(tmp):
    write_recon(tmp, name="jackal_2019-08-02-16-23-30_0_r00", frames=N)
    fx = write_recon(tmp, name="jackal_2019-08-02-16-23-31_0_r01", frames=N)
    b = fx["path"].read_bytes()
    fx["path"].write_bytes(b[: len(b) // 2])
    return "recon", cam(80, 60), ROBOT, 4.0, {}, fx["path"].name, None, True, 2


def recon_missing_key(tmp):
    fx = write_recon(tmp, frames=N)
    with h5py.File(fx["path"], "a") as f:
        del f["jackal/yaw"]
    return "recon", cam(80, 60), ROBOT, 4.0, {}, "jackal/yaw", None, True, 1


CASES = [recon_corrupt_jpeg, recon_truncated_jpeg, gnm_truncated_jpeg, kitti_truncated_png, kitti_corrupt_png,
         kitti_pose_line_wrong_count, recon_nan_odometry, gnm_inf_yaw, kitti_image_count_ne_pose_count,
         gnm_image_count_ne_pose_count, kitti_missing_calib, kitti_missing_times, kitti_sequence_without_poses,
         gnm_empty_trajectory, kitti_non_monotonic_times, recon_truncated_hdf5, recon_missing_key]


def _stage(case, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    fmt, camera, robot, rate, opts, where, frame, whole, sources = case(src)
    st = stage_from_args(fmt, src, tmp_path / "out.zarr", camera, robot, rate, options=opts,
                         params={"min_episode_frames": 2})
    return st, where, frame, whole, sources


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_fail_mode_stops_naming_file_and_frame(case, tmp_path):
    st, where, frame, _whole, _n = _stage(case, tmp_path)
    with pytest.raises(InputError) as ei:
        run_stage(st, on_error="fail", progress=False)
    msg = str(ei.value)
    assert where in msg
    if frame is not None:
        assert ei.value.frame == frame and f"frame {frame}" in msg
    assert not (tmp_path / "out.zarr").exists()  # nothing final is written


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_skip_mode_drops_and_lists_it(case, tmp_path):
    st, where, frame, whole, n_sources = _stage(case, tmp_path)
    outcome = run_stage(st, on_error="skip", progress=False)
    rep = outcome.report
    bad = [s for s in rep["skipped"] if s["kind"] == "bad_input"]
    assert len(bad) == 1, rep["skipped"]
    assert where in bad[0]["file"] or where in bad[0]["reason"]
    assert bad[0]["reason"]
    assert len(rep["sources"]) == n_sources
    for s in rep["sources"]:
        assert s["frames_in"] == s["frames_out"] + s["frames_skipped"]
    c = rep["counts"]
    assert c["frames_in"] == c["frames_out"] + c["frames_skipped"]
    assert c["frames_skipped"] == sum(s["frames"] for s in rep["skipped"])
    store = EpisodeStore(tmp_path / "out.zarr")
    assert store.n_frames == c["frames_out"]
    if whole:
        assert c["sources_skipped"] == 1 and bad[0]["frames"] == bad[0].get("frames")
        assert store.n_frames == N * (n_sources - 1)
    else:
        assert bad[0]["frame"] == frame and bad[0]["frames"] == 1
        assert c["frames_bad"] == 1 and store.n_frames == N - 1
        assert frame not in store.data["source_frame"][:].tolist()
        # the episode does not run across the hole
        assert store.n_episodes == 2 and c["splits_bad_frame"] == 1


def test_cli_exit_codes_and_skip_listing(tmp_path):
    from exaug.cli import main

    src = tmp_path / "src"
    src.mkdir()
    recon_corrupt_jpeg(src)
    cam_file = tmp_path / "cam.yaml"
    cam_file.write_text(yaml.safe_dump(cam(80, 60)))
    robot_file = tmp_path / "robot.yaml"
    robot_file.write_text(yaml.safe_dump({"radius": 0.25, "v_max": 1.0, "w_max": 1.5}))
    args = ["ingest", "--format", "recon", "--src", str(src), "--out", str(tmp_path / "r.zarr"), "--camera",
            str(cam_file), "--robot", str(robot_file), "--rate", "4", "--min-episode-frames", "2"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1
    assert "jackal_2019-08-02-16-23-30_0_r00.hdf5" in r.output and "frame 3" in r.output
    assert "Traceback" not in r.output and not (tmp_path / "r.zarr").exists()
    r = CliRunner().invoke(main, args + ["--on-error", "skip"])
    assert r.exit_code == 0, r.output
    assert "skipped" in r.output and "frame 3" in r.output
    assert EpisodeStore(tmp_path / "r.zarr").n_frames == N - 1


def test_a_source_with_nothing_to_ingest_fails_instead_of_writing_an_empty_store(tmp_path):
    """Only pose-less KITTI sequences (like 11-21): exit 1 naming why, and no store."""
    from click.testing import CliRunner

    from exaug.cli import main

    (tmp_path / "kitti" / "sequences" / "14" / "image_2").mkdir(parents=True)
    out = tmp_path / "ep.zarr"
    res = CliRunner().invoke(main, ["ingest", "--format", "kitti", "--src", str(tmp_path / "kitti"),
                                    "--out", str(out), "--on-error", "skip"])
    assert res.exit_code == 1
    assert "nothing to ingest" in res.output and "poses/14.txt" in res.output
    assert not out.exists()
