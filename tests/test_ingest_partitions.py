"""Ingest partitions by frame range: a long source (a KITTI sequence, a RECON file, a GNM folder)
is split over several partitions (``--partition-frames``), cleaned as one source in the driver,
and the store is the same, byte for byte, with the same counts and the same skipped frames."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from fixtures_formats import write_gnm_traj, write_kitti, write_recon, write_truth
from test_ingest_formats import ROBOT, kitti_camera, small_camera
from test_source_checksums import sums

from exaug.pipeline.errors import InputError
from exaug.pipeline.integrity import FILES_MANIFEST
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import RANGE_MARK, stage_from_args

CAR = {"radius": 0.9, "v_max": 12.0, "w_max": 0.6}


def _ingest(fmt, src, out, camera, robot, rate, frames_per_partition, on_error="fail", options=None):
    st = stage_from_args(fmt, src, out, camera, robot, rate, options=options, params={"min_episode_frames": 3})
    st.partition_frames = frames_per_partition
    return run_stage(st, on_error=on_error, progress=False)


def _same_store(tmp_path, fmt, src, camera, robot, rate, on_error="fail", options=None, size=5, same_skips=True):
    """Ingest ``src`` whole and in ``size``-frame partitions; both reports."""
    whole = _ingest(fmt, src, tmp_path / "whole" / "d.zarr", camera, robot, rate, 10**6, on_error, options).report
    split = _ingest(fmt, src, tmp_path / "split" / "d.zarr", camera, robot, rate, size, on_error, options).report
    assert split["partitions"] > whole["partitions"]
    # the same files, byte for byte (the store's file manifest hashes every file but _stage.json)
    assert (tmp_path / "whole" / "d.zarr" / FILES_MANIFEST).read_bytes() == (tmp_path / "split" / "d.zarr" / FILES_MANIFEST).read_bytes()
    assert split["counts"] == whole["counts"]
    if same_skips:  # the same frames with the same reasons (listed by partition: another order)
        def listed(rep):
            return sorted((s["source"], s["frame"], s["frames"], s["kind"], s["reason"], s["file"]) for s in rep["skipped"])
        assert listed(split) == listed(whole)
    assert [{k: v for k, v in s.items() if k != "partitions"} for s in split["sources"]] == \
        [{k: v for k, v in s.items() if k != "partitions"} for s in whole["sources"]]
    return whole, split


def test_a_kitti_sequence_over_several_partitions_makes_the_same_store(tmp_path):
    write_kitti(tmp_path / "kitti", frames=23)
    whole, split = _same_store(tmp_path, "kitti", tmp_path / "kitti", kitti_camera(), CAR, None)
    assert whole["partitions"] == 1 and split["partitions"] == 5
    assert split["sources"][0]["partitions"] == [f"seq-00{RANGE_MARK}frames-{a:07d}-{min(a + 5, 23):07d}"
                                                 for a in range(0, 23, 5)]
    assert EpisodeStore(tmp_path / "split" / "d.zarr").n_frames == 23


def test_a_recon_file_over_several_partitions_reads_only_its_range_and_makes_the_same_store(tmp_path):
    write_recon(tmp_path / "recon", frames=17)
    write_recon(tmp_path / "recon", name="jackal_2019-08-02-16-23-30_1_r00", frames=4, seed=1)
    _whole, split = _same_store(tmp_path, "recon", tmp_path / "recon", small_camera(80, 60), ROBOT, 4.0, size=6)
    assert split["partitions"] == 3 + 1  # the 4-frame file stays one partition
    assert EpisodeStore(tmp_path / "split" / "d.zarr").n_frames == 21


def test_cleaning_and_skipped_frames_across_partition_boundaries_are_the_same(tmp_path):
    """A backwards stretch, an odometry jump and an undecodable frame each straddle or sit next to
    a partition boundary; true depth rides along: every frame is accounted for as before."""
    data = tmp_path / "gnm"
    write_gnm_traj(data, "t0", frames=26, speed=0.4, yaw_rate=0.0)
    write_gnm_traj(data, "t1", frames=7, seed=3)
    pkl = data / "t0" / "traj_data.pkl"
    d = pickle.loads(pkl.read_bytes())
    yaw0 = float(np.ravel(d["yaw"])[0])
    heading = np.array([math.cos(yaw0), math.sin(yaw0)])
    pos = d["position"]
    pos[4:6] -= heading * np.array([[0.15], [0.3]])  # frames 4, 5 driven backwards: across the 5-frame boundary
    pos[6:] -= heading * 0.3
    pos[15:] += 5.0  # an odometry jump at frame 15, the first of a partition
    pkl.write_bytes(pickle.dumps(d))
    (data / "t0" / "19.jpg").write_bytes(b"\xff\xd8 not a jpeg")  # undecodable: skipped with --on-error skip
    rng = np.random.default_rng(0)
    write_truth(data, "gs", [("ep0", "t0", rng.uniform(0.5, 9, (26, 48, 64)).astype(np.float16)),
                             ("ep1", "t1", rng.uniform(0.5, 9, (7, 48, 64)).astype(np.float16))],
                small_camera(64, 48))
    whole, split = _same_store(tmp_path, "gnm", data, small_camera(64, 48), ROBOT, 4.0, on_error="skip")
    c = split["counts"]
    assert c["frames_backwards"] == 2 and c["splits_pose_jump"] == 1 and c["frames_bad"] == 1
    assert c["frames_in"] == c["frames_out"] + c["frames_skipped"] == 33
    assert sum(s["frames"] for s in split["skipped"]) == c["frames_skipped"]
    st = EpisodeStore(tmp_path / "split" / "d.zarr")
    assert st.has_depth_true
    assert [(e["first_source_frame"], e["frames"]) for e in st.attrs["episodes"]][:3] == [(0, 4), (6, 9), (15, 4)]


def test_a_source_refused_in_its_first_partition_is_refused_whole(tmp_path):
    """The checksums of a source are verified in its first partition; when they fail (--on-error
    skip), the frames its other partitions decoded are skipped too, with the reason."""
    src = tmp_path / "src"
    write_gnm_traj(src, "t0", frames=12)
    write_gnm_traj(src, "t1", frames=4, seed=1)
    names = [f"{t}/{k}.jpg" for t, n in (("t0", 12), ("t1", 4)) for k in range(n)]
    (tmp_path / "SUMS").write_text(sums(src, names))
    (src / "t0" / "3.jpg").write_bytes((src / "t0" / "4.jpg").read_bytes())  # intact JPEG, wrong bytes
    options = {"checksums": str(tmp_path / "SUMS")}
    with pytest.raises(InputError, match="3.jpg"):
        _ingest("gnm", src, tmp_path / "fail.zarr", small_camera(64, 48), ROBOT, 4.0, 5, options=options)
    whole, split = _same_store(tmp_path, "gnm", src, small_camera(64, 48), ROBOT, 4.0, on_error="skip",
                               options=options, same_skips=False)
    c = split["counts"]
    assert c["sources_skipped"] == 1 and c["frames_out"] == 4 and c["frames_skipped"] == 12
    assert [s["frames"] for s in split["skipped"]] == [5, 5, 2]
    assert "3.jpg" in split["skipped"][0]["file"] and "refused in another of its partitions" in split["skipped"][1]["reason"]
