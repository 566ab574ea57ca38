"""Exports for external trainers: webdataset tars, GNM/ViNT trajectory folders, Zarr format 2 (ReplayBuffer)."""

import json
import pickle
import tarfile

import cv2
import numpy as np
import yaml
from click.testing import CliRunner

from exaug.cli import main
from exaug.pipeline.stores import SHARD_SCHEMA, StoreWriter
from exaug.stages.export_formats import decode_png


def make_shard(path, episode_lengths=(5, 3), h=16, w=16, sources=None, rate=4.0):
    """A shard in the documented layout (ShardStore): random images and masks, poses along x at
    0.25 m a frame, NaN commands but one, clouds of 0 to 4 points."""
    n = sum(episode_lengths)
    rng = np.random.default_rng(0)
    sources = sources or [f"run_{e}.hdf5" for e in range(len(episode_lengths))]
    episodes = [{"source": s, "first_source_frame": 0, "frames": k, "split": None, "truth_id": None}
                for s, k in zip(sources, episode_lengths)]
    camera = {"model": "pinhole", "width": w, "height": h, "fx": 10.0, "fy": 10.0, "cx": (w - 1) / 2,
              "cy": (h - 1) / 2, "mount": {"xyz": [0.2, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}}
    attrs = {"dataset": "toy", "camera_name": "cam", "rate": rate, "camera": camera, "episodes": episodes,
             "robot": {"radius": 0.3, "v_max": 1.0, "w_max": 1.0}, "provenance": {"stage": "render"}}
    wr = StoreWriter(path, SHARD_SCHEMA, attrs=attrs)
    wr.appender("data/image", (n, h, w, 3), np.uint8).append(rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8))
    wr.appender("data/valid", (n, h, w), bool).append(rng.random((n, h, w)) > 0.3)
    pose = np.zeros((n, 3))
    pose[:, 0] = np.arange(n) * 0.25
    pose[:, 2] = np.linspace(0, 0.5, n)
    cmd = np.full((n, 2), np.nan)
    cmd[1] = [0.5, -0.1]
    ends = np.cumsum(episode_lengths).astype(np.int64)
    wr.write("data/time", np.arange(n) / 4.0)
    wr.write("data/pose", pose)
    wr.write("data/vel", np.tile([1.0, 0.0], (n, 1)))
    wr.write("data/cmd", cmd)
    wr.write("data/collision", np.arange(n) % 4 == 3)
    wr.write("data/source_frame", np.arange(n, dtype=np.int64) + 7)
    wr.write("data/episode", np.searchsorted(ends, np.arange(n), side="right").astype(np.int64))
    wr.write("meta/episode_ends", ends)
    counts = np.arange(n) % 5
    wr.write("clouds/points", rng.normal(size=(counts.sum(), 3)).astype(np.float32))
    wr.write("clouds/weights", rng.random(counts.sum()).astype(np.float32) + 0.1)
    wr.write("clouds/offsets", np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))
    wr.close()
    (path / "_stage.json").write_text(json.dumps({"fingerprint": "f" * 64}))
    return n, counts


def export(tmp_path, *args, shard="s.zarr", out="o"):
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / shard), "--out", str(tmp_path / out),
                                    *args])
    assert res.exit_code == 0, res.output
    return tmp_path / out, res.output


def test_webdataset_export_is_reproducible_with_one_tar_per_block(tmp_path):
    n, _ = make_shard(tmp_path / "s.zarr")
    a, _ = export(tmp_path, "--frames-per-tar", "4", out="a")
    b, _ = export(tmp_path, "--frames-per-tar", "4", out="b")
    tars = sorted(a.glob("*.tar"))
    assert [t.name for t in tars] == ["toy-cam-000000.tar", "toy-cam-000001.tar"]
    assert [t.read_bytes() for t in tars] == [t.read_bytes() for t in sorted(b.glob("*.tar"))]
    with tarfile.open(tars[1]) as tf:
        names = tf.getnames()
    assert "toy_cam_e00001_f000000.pose.npy" in names and "toy_cam_e00001_f000000.valid.npy" in names


def test_webdataset_export_batches_in_a_two_worker_loader_and_matches_the_shard(tmp_path):
    import torch
    import webdataset as wds

    from exaug.pipeline.stores import ShardStore

    n, counts = make_shard(tmp_path / "s.zarr", episode_lengths=(20, 20), h=12, w=16)
    out, _ = export(tmp_path)
    info = json.loads((out / "info.json").read_text())
    urls = [str(out / t["name"]) for t in info["tars"]]
    assert len(urls) >= 2  # the default size gives every worker a tar (8 tars for 40 frames)
    fields = ("png", "valid.npy", "time.npy", "pose.npy", "vel.npy", "cmd.npy", "collision.npy", "cloud.npy",
              "cloud_n.npy", "json")
    # decode_png: webdataset's "rgb8" decoder needs Pillow, which this venv lacks (same arrays)
    ds = wds.WebDataset(urls, shardshuffle=False).decode(decode_png).to_tuple(*fields).batched(8)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    rows = {}
    for img, valid, t, pose, vel, cmd, coll, cloud, cloud_n, ident in loader:
        assert img.shape[1:] == (12, 16, 3) and valid.shape[1:] == (12, 16) and pose.shape[1:] == (3,)
        assert cloud.shape[1:] == (int(counts.max()), 4) and cloud_n.shape == t.shape
        for j in range(len(t)):  # .batched keeps the json dicts as a list
            rows[(ident[j]["episode"], ident[j]["frame"])] = (
                img[j], valid[j], t[j], pose[j], vel[j], cmd[j], coll[j], cloud[j], int(cloud_n[j]),
                ident[j]["source_frame"])
    s = ShardStore(tmp_path / "s.zarr")
    assert len(rows) == n
    for i in range(n):
        e = int(s.episode_of(i))
        img, valid, t, pose, vel, cmd, coll, cloud, k, src = rows[(e, i - s.episode_bounds(e)[0])]
        assert np.array_equal(np.asarray(img), s.image(i)) and np.asarray(valid).dtype == bool
        assert np.array_equal(np.asarray(valid), s.valid(i))
        assert float(t) == s.data["time"][i] and np.array_equal(np.asarray(pose), s.data["pose"][i])
        assert np.array_equal(np.asarray(vel), s.data["vel"][i]) and bool(coll) == s.data["collision"][i]
        assert np.array_equal(np.asarray(cmd), s.data["cmd"][i], equal_nan=True)  # NaN: unknown
        pts, w = s.cloud(i)
        assert k == counts[i] and src == i + 7
        assert np.array_equal(np.asarray(cloud)[:k], np.c_[pts, w]) and not np.asarray(cloud)[k:].any()
    assert info["episode_ends"] == [20, 40] and info["shard"]["rate"] == 4.0
    assert info["shard"]["camera"]["mount"]["xyz"] == [0.2, 0.0, 0.3] and info["shard"]["robot"]["radius"] == 0.3
    assert info["shard"]["provenance"] == {"stage": "render"} and info["cloud_points"] == int(counts.max())


def test_webdataset_samples_collate_with_torchs_default_collate(tmp_path):
    import torch
    import webdataset as wds

    make_shard(tmp_path / "s.zarr", h=12, w=16)
    out, _ = export(tmp_path, "--cloud-points", "2")
    ds = wds.WebDataset(sorted(str(p) for p in out.glob("*.tar")), shardshuffle=False).decode(decode_png)
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert batch["png"].shape == (4, 12, 16, 3) and batch["pose.npy"].shape == (4, 3)
    assert batch["cmd.npy"].dtype == torch.float64 and batch["cloud.npy"].shape == (4, 2, 4)
    # frame 3 has 3 points: two kept, their weights scaled so the total area is kept
    assert batch["cloud_n.npy"].tolist() == [0, 1, 2, 2]


def test_gnm_export_names_trajectories_after_sources_and_keys_the_spacing_for_vint(tmp_path):
    make_shard(tmp_path / "s.zarr", episode_lengths=(5, 3, 2, 2),
               sources=["recon_release/jackal_a.hdf5", "recon_release/jackal_a.hdf5", "a/t", "b/t"])
    out, printed = export(tmp_path, "--format", "gnm", "--dataset-name", "exaug_toy")
    names = (out / "traj_names.txt").read_text().split()
    # two episodes cut from one recording; two sources named alike keep their folders
    assert names == ["recon_release_jackal_a_0", "recon_release_jackal_a_1", "a_t_0", "b_t_0"]
    make_shard(tmp_path / "u.zarr", sources=["recon_release/jackal_a.hdf5", "recon_release/jackal_b.hdf5"])
    unique, _ = export(tmp_path, "--format", "gnm", shard="u.zarr", out="u")
    assert (unique / "traj_names.txt").read_text().split() == ["jackal_a_0", "jackal_b_0"]
    traj = pickle.loads((out / names[0] / "traj_data.pkl").read_bytes())
    assert traj["position"].shape == (5, 2) and traj["yaw"].shape == (5,)
    assert sorted(p.name for p in (out / names[0]).glob("*.jpg")) == [f"{i}.jpg" for i in range(5)]
    data_cfg = yaml.safe_load((out / "data_config.yaml").read_text())
    assert data_cfg == {"exaug_toy": {"metric_waypoint_spacing": 0.25}}
    train = yaml.safe_load((out / "vint_datasets.yaml").read_text())["datasets"]["exaug_toy"]
    assert train["data_folder"] == str(out.resolve()) and train["train"].endswith("exaug_toy/train/")
    assert "metric_waypoint_spacing: 0.2500" in printed and "data_split.py" in printed
    assert "exaug_toy:\n    data_folder:" in printed


def test_gnm_crop_and_pad_fit_vints_four_by_three_crop(tmp_path):
    from exaug.stages.export_formats import vint_crop_window

    make_shard(tmp_path / "s.zarr", h=16, w=16)
    crop, _ = export(tmp_path, "--format", "gnm", "--crop", "4:3", out="c")
    pad, _ = export(tmp_path, "--format", "gnm", "--pad", "4:3", out="p")
    img_c = cv2.imread(str(crop / "run_0_0" / "0.jpg"))
    img_p = cv2.imread(str(pad / "run_0_0" / "0.jpg"))
    assert img_c.shape[:2] == (12, 16) and img_p.shape[:2] == (16, 21)
    for img in (img_c, img_p):  # ViNT's own centre crop then keeps the whole exported image
        assert vint_crop_window(img.shape[1], img.shape[0]) == (0, 0, img.shape[1], img.shape[0])
    info_c = json.loads((crop / "info.json").read_text())
    assert (info_c["camera"]["width"], info_c["camera"]["height"]) == (16, 12)
    assert info_c["camera"]["cy"] == 7.5 - 2  # two rows cut from the top
    info_p = json.loads((pad / "info.json").read_text())
    assert info_p["camera"]["cx"] == 7.5 + 2 and info_p["vint"]["window"] == [-2, 0, 21, 16]
    assert img_p[:, :2].mean() < 30 < 80 < img_p[:, 2:18].mean()  # a black margin, the image inside


def test_crop_or_pad_outside_gnm_and_bad_aspects_are_usage_errors(tmp_path):
    make_shard(tmp_path / "s.zarr")
    for args in (["--crop", "4:3"], ["--format", "gnm", "--crop", "4:3", "--pad", "4:3"],
                 ["--format", "gnm", "--crop", "4x3"], ["--format", "gnm", "--pad", "0:3"]):
        res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "s.zarr"), "--out",
                                        str(tmp_path / "o"), *args])
        assert res.exit_code == 2 and "--crop" in res.output or "--pad" in res.output, (args, res.output)
        assert not (tmp_path / "o").exists()


def test_zarr2_export_is_the_shard_layout_in_zarr_format_2(tmp_path):
    import zarr

    from exaug.pipeline.stores import ShardStore

    n, counts = make_shard(tmp_path / "s.zarr", episode_lengths=(300, 200), h=8, w=8)
    out, _ = export(tmp_path, "--format", "zarr2", "--workers", "2")
    assert not (out / "zarr.json").exists() and json.loads((out / ".zgroup").read_text())["zarr_format"] == 2
    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    s = ShardStore(tmp_path / "s.zarr")
    assert sorted(root["data"].keys()) == sorted(s.data.keys())
    assert np.array_equal(root["meta/episode_ends"][:], [300, 500])
    for key in s.data.keys():
        arr = root["data"][key]
        assert arr.shape[0] == n  # ReplayBuffer asserts every data/ array has episode_ends[-1] rows
        assert np.array_equal(arr[:], s.data[key][:], equal_nan=arr.dtype.kind == "f"), key
        meta = json.loads((out / "data" / key / ".zarray").read_text())
        assert meta["compressor"]["id"] == "blosc" and meta["chunks"][1:] == list(arr.shape[1:])
    img_chunk = json.loads((out / "data" / "image" / ".zarray").read_text())["chunks"][0]
    assert img_chunk == n  # 8x8 images: the whole shard fits one 2 MB chunk, not a file per frame
    for key in ("points", "weights", "offsets"):
        assert np.array_equal(root["clouds"][key][:], s.clouds[key][:])
    assert root.attrs["camera_name"] == "cam" and root.attrs["zarr_format"] == 2


def test_zarr2_export_chunks_large_frames_across_partitions(tmp_path, monkeypatch):
    import zarr

    from exaug.pipeline.stores import ShardStore
    from exaug.stages import export as export_mod

    # 320x240 frames: 230 kB each, 8 frames a 2 MB chunk; 40 frames = 5 chunks, written by three
    # partitions of 16 frames (256 by default) and gathered into one array
    monkeypatch.setattr(export_mod, "ZARR2_BLOCK_FRAMES", 16)
    n, _ = make_shard(tmp_path / "s.zarr", episode_lengths=(25, 15), h=240, w=320)
    out, printed = export(tmp_path, "--format", "zarr2")
    assert " 3/3 " in printed  # three partitions
    root = zarr.open_group(str(out), mode="r", zarr_format=2)
    assert root["data/image"].chunks == (8, 240, 320, 3)
    assert sorted(p.name for p in (out / "data" / "image").iterdir() if not p.name.startswith(".")) == \
        [f"{k}.0.0.0" for k in range(5)]
    assert np.array_equal(root["data/image"][:], ShardStore(tmp_path / "s.zarr").data["image"][:])


def test_export_refuses_a_store_that_is_not_a_shard(tmp_path):
    (tmp_path / "x").mkdir()
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "x"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "not a store" in res.output


# ---------------------------------------------------------------------------- LeRobot v3.0 (pyarrow only)


def _lerobot_rows(out):
    """The data parquet files' rows (pyarrow only), in file order, with each file's row groups."""
    import pyarrow.parquet as pq

    info = json.loads((out / "meta" / "info.json").read_text())
    files = sorted((out / "data").rglob("*.parquet"))
    rows, groups = [], []
    for f in files:
        pf = pq.ParquetFile(f)
        groups.append([pf.metadata.row_group(g).num_rows for g in range(pf.num_row_groups)])
        rows += pf.read().to_pylist()
    return info, files, rows, groups


def test_lerobot_export_is_the_v3_layout_and_equals_the_shard(tmp_path):
    """The layout lerobot 0.7.1's LeRobotDataset reads (docs/check_lerobot.py loads it there), checked
    with pyarrow alone: info.json, the data rows against the shard, tasks, episodes and stats."""
    import pyarrow.parquet as pq

    from exaug.pipeline.stores import ShardStore

    n, counts = make_shard(tmp_path / "s.zarr", episode_lengths=(5, 3), h=12, w=16)
    out, printed = export(tmp_path, "--format", "lerobot")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()) == [
        "_files.json", "_stage.json", "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
        "meta/exaug.json", "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    assert 'LeRobotDataset("local/toy_cam", root=' in printed
    info, _files, rows, groups = _lerobot_rows(out)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 4 and info["video_path"] is None
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, 8, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["splits"] == {"train": "0:2"} and info["chunks_size"] == 1000
    ft = info["features"]
    assert ft["observation.image"]["shape"] == [12, 16, 3] and ft["observation.image"]["dtype"] == "image"
    assert ft["observation.image"]["names"] == ["height", "width", "channel"]  # lerobot transposes to CHW
    assert ft["observation.image"]["info"]["camera"]["mount"]["xyz"] == [0.2, 0.0, 0.3]
    assert ft["action"]["info"]["robot"] == {"radius": 0.3, "v_max": 1.0, "w_max": 1.0}
    assert ft["timestamp"]["info"]["rate_hz"] == 4.0
    assert ft["exaug.valid"] == {"dtype": "bool", "shape": [12, 16], "names": ["height", "width"],
                                 "info": ft["exaug.valid"]["info"]}
    assert ft["exaug.cloud"]["shape"] == [int(counts.max()), 4]
    # lerobot policies take every observation.* key as an input: only the image and the state are
    assert sorted(k for k in ft if k.startswith("observation.")) == ["observation.image", "observation.state"]
    # one row group per episode, every column of the schema lerobot's reader casts to
    assert groups == [[5, 3]]
    schema = pq.read_schema(out / "data" / "chunk-000" / "file-000.parquet")
    assert schema.names == list(ft)
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.image"] == {"_type": "Image"} and hf["exaug.valid"]["_type"] == "Array2D"
    s = ShardStore(tmp_path / "s.zarr")
    assert len(rows) == n
    for i, r in enumerate(rows):
        e = int(s.episode_of(i))
        a, _b = s.episode_bounds(e)
        img = cv2.imdecode(np.frombuffer(r["observation.image"]["bytes"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.array_equal(img, s.image(i)) and np.array_equal(np.array(r["exaug.valid"]), s.valid(i))
        assert np.array_equal(np.float32(r["observation.state"]), np.float32(s.data["pose"][i]))
        assert np.array_equal(np.float32(r["action"]), np.float32(s.data["vel"][i]))
        cmd = s.data["cmd"][i]
        assert r["exaug.cmd_known"] == bool(np.isfinite(cmd).all()) == (i == 1)  # one known command
        assert np.array_equal(np.float32(r["exaug.cmd"]), np.float32(cmd) if i == 1 else np.zeros(2, np.float32))
        pts, w = s.cloud(i)
        cloud = np.array(r["exaug.cloud"], np.float32)
        k = r["exaug.cloud_n"]
        assert k == counts[i] and np.array_equal(cloud[:k], np.c_[pts, w]) and not cloud[k:].any()
        assert r["exaug.collision"] == bool(s.data["collision"][i]) and r["exaug.source_frame"] == i + 7
        assert r["timestamp"] == np.float32(s.data["time"][i] - s.data["time"][a])
        assert (r["frame_index"], r["episode_index"], r["index"], r["task_index"]) == (i - a, e, i, 0)
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "navigate: toy dataset seen by the cam camera"}]
    # pandas reads the task strings as the index, where lerobot looks them up
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [(x["episode_index"], x["length"], x["dataset_from_index"], x["dataset_to_index"], x["tasks"])
            for x in eps] == [(0, 5, 0, 5, [tasks[1][0].as_py()]), (1, 3, 5, 8, [tasks[1][0].as_py()])]
    assert all(x["data/chunk_index"] == 0 and x["data/file_index"] == 0 for x in eps)

    # stats: what lerobot normalises with, computed here from the shard with numpy
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert "exaug.valid" not in stats and "exaug.cloud" not in stats
    qs = (0.01, 0.10, 0.50, 0.90, 0.99)
    images = s.data["image"][:].reshape(-1, 3) / 255.0
    img = stats["observation.image"]
    assert np.array(img["mean"]).shape == (3, 1, 1) and img["count"] == [n]
    for key, fn in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)):
        assert np.allclose(np.array(img[key]).ravel(), fn(images, axis=0), rtol=0, atol=1e-12), key
    for q, key in zip(qs, ("q01", "q10", "q50", "q90", "q99")):
        assert np.allclose(np.array(img[key]).ravel(), np.quantile(images, q, axis=0), atol=1e-12), key
    pose32 = s.data["pose"][:].astype(np.float32).astype(np.float64)
    st = stats["observation.state"]
    assert np.allclose(st["mean"], pose32.mean(axis=0)) and np.allclose(st["std"], pose32.std(axis=0))
    assert np.allclose(st["q50"], np.median(pose32, axis=0)) and st["count"] == [n]
    assert np.allclose(stats["action"]["max"], s.data["vel"][:].max(axis=0)) and stats["index"]["max"] == [n - 1]
    assert stats["timestamp"]["min"] == [0.0] and stats["exaug.cmd_known"]["mean"] == [1 / n]
    # per episode, as lerobot's writer keeps them in the episodes table
    ep1 = eps[1]
    assert np.allclose(ep1["stats/observation.state/mean"], pose32[5:].mean(axis=0))
    assert ep1["stats/observation.image/count"] == [3] and np.array(ep1["stats/observation.image/mean"]).shape == (3, 1, 1)
    assert np.allclose(np.array(ep1["stats/observation.image/mean"]).ravel(),
                       s.data["image"][5:].reshape(-1, 3).mean(axis=0) / 255.0)
    exaug_info = json.loads((out / "meta" / "exaug.json").read_text())
    assert exaug_info["shard"]["provenance"] == {"stage": "render"} and exaug_info["episode_ends"] == [5, 8]


def test_lerobot_export_is_reproducible_and_splits_files_at_episodes(tmp_path, monkeypatch):
    from exaug.stages import export_lerobot

    make_shard(tmp_path / "s.zarr", episode_lengths=(6, 4, 5), h=40, w=40)
    a, _ = export(tmp_path, "--format", "lerobot", out="a")
    b, _ = export(tmp_path, "--format", "lerobot", "--workers", "2", out="b")
    for f in sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.suffix in (".parquet", ".json")
                    and not p.name.startswith("_")):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    # 40x40 frames: 6.7 kB each as counted (frame_bytes); a 0.07 MB limit holds the first two episodes, not the third
    monkeypatch.setattr(export_lerobot, "DATA_FILE_MB", 0.07)
    c, printed = export(tmp_path, "--format", "lerobot", "--workers", "2", out="c")
    info, files, rows, groups = _lerobot_rows(c)
    assert [f.name for f in files] == ["file-000.parquet", "file-001.parquet"] and groups == [[6, 4], [5]]
    assert [r["index"] for r in rows] == list(range(15)) and " 2/2 " in printed
    import pyarrow.parquet as pq

    eps = pq.read_table(c / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [x["data/file_index"] for x in eps] == [0, 0, 1]
    assert json.loads((c / "meta" / "stats.json").read_text()) == json.loads((a / "meta" / "stats.json").read_text())


def test_lerobot_fps_is_the_rate_rounded_and_a_rate_far_from_an_integer_is_refused(tmp_path):
    make_shard(tmp_path / "s.zarr", rate=9.999999999999991)  # KITTI's, from its timestamps
    out, _ = export(tmp_path, "--format", "lerobot")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 10 and info["features"]["timestamp"]["info"]["rate_hz"] == 9.999999999999991
    make_shard(tmp_path / "t.zarr", rate=3.3)
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "t.zarr"), "--format", "lerobot",
                                    "--out", str(tmp_path / "o2")])
    assert res.exit_code == 1 and str(tmp_path / "t.zarr") in res.output and "3.3 Hz" in res.output, res.output
    assert "integer" in res.output and not (tmp_path / "o2").exists()


def test_lerobot_export_without_pyarrow_says_what_to_install(tmp_path, monkeypatch):
    import sys

    make_shard(tmp_path / "s.zarr")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow raises ImportError
    res = CliRunner().invoke(main, ["export", "--shard", str(tmp_path / "s.zarr"), "--format", "lerobot",
                                    "--out", str(tmp_path / "o")])
    assert res.exit_code == 1 and "exaug[lerobot]" in res.output and not (tmp_path / "o").exists()
