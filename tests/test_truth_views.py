"""True-view shards: the evaluation camera's own ray-cast views of held-out synthetic worlds."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from exaug.pipeline.cameras import Camera
from exaug.pipeline.manifests import load_camera
from exaug.pipeline.runner import Input, run_stage
from exaug.pipeline.stores import ShardStore
from exaug.stages.truth_views import TRUE_VIEWS, TruthViewStage
from exaug.synth import load_world

sys.path.insert(0, str(Path(__file__).parent))
import tiny_chain  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def truth_shard(tmp_path_factory):
    root = tmp_path_factory.mktemp("truth")
    synth, ingest, depth, clouds, _render = tiny_chain.chain(root)
    for st in (synth, ingest, depth, clouds):
        run_stage(st, progress=False)
    cam = load_camera(REPO / "manifests" / "cameras" / "vizbot_spherical.yaml")
    inputs = {"episodes": Input(ingest.out, producer=ingest), "depth": Input(depth.out, producer=depth),
              "clouds": Input(clouds.out, producer=clouds)}
    st = TruthViewStage(root / "truth" / cam["name"] / "recon.zarr", inputs=inputs,
                        params={"block_frames": tiny_chain.BLOCK},
                        config={"camera": cam, "camera_name": cam["name"], "radii": [0.35, 1.0]},
                        label="truth-render")
    run_stage(st, progress=False)
    return st.out, synth.out, cam, clouds.out, inputs


def test_true_view_is_the_world_seen_by_the_evaluation_camera_at_the_frame_pose(truth_shard):
    out, raw, cam_dict, clouds, _inputs = truth_shard
    sh = ShardStore(out)
    cam = Camera.from_manifest(cam_dict)
    assert sh.attrs["views"] == TRUE_VIEWS and sh.attrs["camera"]["mount"] == cam_dict["mount"]
    assert sh.attrs["depth_estimator"] == "gt"
    eps = sh.attrs["episodes"]
    for i in (0, sh.n_frames // 2 + 1, sh.n_frames - 1):
        e = int(sh.data["episode"][i])
        tid = eps[e]["truth_id"]
        x, y, yaw = sh.data["pose"][i]
        gz = np.load(raw / "_truth" / tid / "ground_z.npy")[int(sh.data["source_frame"][i])]
        want, _z = load_world(raw, tid).render(cam, [x, y, gz, yaw])
        assert np.array_equal(sh.image(i), want), i
        assert np.array_equal(sh.valid(i), cam.valid_mask())
    # the J_geo clouds are the true-depth clouds stage's, frame for frame
    from exaug.pipeline.stores import CloudStore

    cs = CloudStore(clouds)
    assert np.array_equal(sh.cloud_offsets, cs.offsets)
    assert np.array_equal(sh.cloud(3)[0], cs.cloud(3)[0])


def test_true_view_shard_records_how_often_paths_pass_near_obstacles(truth_shard):
    sh = ShardStore(truth_shard[0])
    near = sh.attrs["near_obstacle"]
    assert near["r_s"] == [0.35, 1.0] and near["n_frames"] == sh.n_frames
    assert 0.0 <= near["paths"][0] <= near["paths"][1] <= 1.0


def test_true_off_path_views_are_the_world_seen_from_the_offset_robot(truth_shard, tmp_path):
    from exaug.pipeline.viewsynth import offpath_offsets
    from exaug.stages.truth_views import offset_pose

    out, raw, cam_dict, _clouds, inputs = truth_shard
    plain = ShardStore(out)
    st = TruthViewStage(tmp_path / "off.zarr", inputs=inputs,
                        params={"block_frames": tiny_chain.BLOCK},
                        config={"camera": cam_dict, "camera_name": cam_dict["name"],
                                "offpath": {"lateral": 0.3, "yaw": 0.4, "seed": 0}},
                        label="truth-render")
    run_stage(st, progress=False)
    sh = ShardStore(st.out)
    cam = Camera.from_manifest(cam_dict)
    offs = offpath_offsets(range(sh.n_frames), 0.3, 0.4, 0)
    assert np.array_equal(sh.data["offpath"][:], offs) and sh.attrs["offpath"]["lateral"] == 0.3
    for i in (1, sh.n_frames - 2):
        assert np.array_equal(sh.image(i), plain.image(i))  # the recorded views are unchanged
        e = int(sh.data["episode"][i])
        x, y, yaw = sh.data["pose"][i]
        want, _z = load_world(raw, sh.attrs["episodes"][e]["truth_id"]).render(cam, offset_pose([x, y, yaw], offs[i]))
        assert np.array_equal(sh.data["offpath_image"][i], want), i
