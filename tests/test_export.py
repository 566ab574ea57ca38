"""Exports for external trainers: webdataset tars and GNM-format trajectory folders."""

import io
import json
import pickle
import tarfile

import numpy as np
from click.testing import CliRunner

from exaug.cli import main
from exaug.pipeline.stores import SHARD_SCHEMA, StoreWriter


def make_shard(path, episode_lengths=(5, 3), h=16, w=16):
    n = sum(episode_lengths)
    rng = np.random.default_rng(0)
    wr = StoreWriter(path, SHARD_SCHEMA, attrs={"dataset": "toy", "camera_name": "cam", "rate": 4.0})
    wr.appender("data/image", (n, h, w, 3), np.uint8).append(rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8))
    wr.appender("data/valid", (n, h, w), bool).append(np.ones((n, h, w), bool))
    pose = np.zeros((n, 3))
    pose[:, 0] = np.arange(n) * 0.25
    wr.write("data/time", np.arange(n) / 4.0)
    wr.write("data/pose", pose)
    wr.write("data/vel", np.tile([1.0, 0.0], (n, 1)))
    wr.write("data/cmd", np.full((n, 2), np.nan))
    wr.write("data/collision", np.zeros(n, bool))
    wr.write("meta/episode_ends", np.cumsum(episode_lengths).astype(np.int64))
    counts = np.arange(n) % 3 + 1
    wr.write("clouds/points", rng.normal(size=(counts.sum(), 3)).astype(np.float32))
    wr.write("clouds/weights", np.ones(counts.sum(), np.float32))
    wr.write("clouds/offsets", np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    wr.close()
    (path / "_stage.json").write_text(json.dumps({"fingerprint": "f" * 64}))
    return n, counts


def test_webdataset_export_has_every_frame_with_its_cloud_and_is_reproducible(tmp_path):
    n, counts = make_shard(tmp_path / "s.zarr")
    for out in ("a", "b"):
        res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "s.zarr"), "--out",
                                        str(tmp_path / out), "--frames-per-tar", "4"])
        assert res.exit_code == 0, res.output
    tars = sorted((tmp_path / "a").glob("*.tar"))
    assert [t.name for t in tars] == ["toy-cam-000000.tar", "toy-cam-000001.tar"]
    assert [t.read_bytes() for t in tars] == [t.read_bytes() for t in sorted((tmp_path / "b").glob("*.tar"))]
    members = {}
    for t in tars:
        with tarfile.open(t) as tf:
            for m in tf.getmembers():
                members[m.name] = tf.extractfile(m).read()
    keys = sorted({k.split(".")[0] for k in members})
    assert len(keys) == n
    assert keys[0] == "toy_cam_e00000_f000000" and "toy_cam_e00001_f000002" in keys
    meta = json.loads(members["toy_cam_e00001_f000000.json"])
    assert meta["episode"] == 1 and meta["frame"] == 0 and meta["pose"][0] == 1.25
    cloud = np.load(io.BytesIO(members["toy_cam_e00001_f000000.cloud.npy"]))
    assert cloud.shape == (counts[5], 4)


def test_gnm_export_writes_trajectory_folders(tmp_path):
    make_shard(tmp_path / "s.zarr")
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "s.zarr"), "--format", "gnm",
                                    "--out", str(tmp_path / "g")])
    assert res.exit_code == 0, res.output
    names = (tmp_path / "g" / "traj_names.txt").read_text().split()
    assert names == ["toy_cam_e00000", "toy_cam_e00001"]
    traj = pickle.loads((tmp_path / "g" / names[0] / "traj_data.pkl").read_bytes())
    assert traj["position"].shape == (5, 2) and traj["yaw"].shape == (5,)
    assert sorted(p.name for p in (tmp_path / "g" / names[0]).glob("*.jpg")) == [f"{i}.jpg" for i in range(5)]
    assert "metric_waypoint_spacing: 0.2500" in (tmp_path / "g" / "data_config.yaml").read_text()


def test_export_refuses_a_store_that_is_not_a_shard(tmp_path):
    (tmp_path / "x").mkdir()
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "x"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "not a store" in res.output
