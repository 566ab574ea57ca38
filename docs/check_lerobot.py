"""Check an ``exaug export --format lerobot`` dataset with lerobot's own LeRobotDataset, offline.

Run it with the Python of a venv that has lerobot (not the project's: lerobot pins its own torch)::

    python3.12 -m venv /tmp/lerobot-venv && /tmp/lerobot-venv/bin/pip install 'lerobot[dataset]==0.7.1'
    .venv/bin/exaug export --shard SHARD --format lerobot --out DIR
    /tmp/lerobot-venv/bin/python docs/check_lerobot.py --shard SHARD --export DIR

The shard is read by exaug's own reader in the project's venv (``--exaug-python``, default
``.venv/bin/python``), the export by ``LeRobotDataset(repo_id, root=DIR)`` with the Hub offline.
It asserts that every frame equals the shard (image, mask, state, action, commands, padded
cloud, time and indices, task), that a DataLoader with 2 workers batches it, that
``delta_timestamps`` action chunks are the shard's next velocities and are padded exactly past
each episode's end, and that the metadata (fps, totals, stats) are the shard's; then a small ACT
policy built from the dataset's metadata takes the image and the state as its inputs (not the
``exaug.*`` features), normalises with stats.json and trains ``--act-steps`` steps.  Prints one
line per check and ``lerobot check: OK`` at the end; exits non-zero on the first mismatch.
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# The shard's arrays as exaug reads them, padded as the export pads them: run by the project's venv.
DUMP = r"""
import json, sys
import numpy as np
from exaug.pipeline.stores import ShardStore
from exaug.stages.export_formats import padded_cloud
shard, export, out = sys.argv[1:4]
s = ShardStore(shard)
size = json.load(open(f"{export}/meta/info.json"))["features"]["exaug.cloud"]["shape"][0]
cloud = np.zeros((s.n_frames, size, 4), np.float32)
cloud_n = np.zeros(s.n_frames, np.int64)
for i in range(s.n_frames):
    cloud[i], cloud_n[i] = padded_cloud(*s.cloud(i), size)
d = s.data
np.savez(out, image=d["image"][:], valid=d["valid"][:], pose=d["pose"][:], vel=d["vel"][:], cmd=d["cmd"][:],
         collision=d["collision"][:], source_frame=d["source_frame"][:], time=d["time"][:],
         episode_ends=np.asarray(s.episode_ends), cloud=cloud, cloud_n=cloud_n,
         attrs=np.array(json.dumps({k: s.attrs.get(k) for k in ("dataset", "camera_name", "rate", "camera", "robot")})))
"""


def ok(msg: str) -> None:
    print(f"  ok: {msg}", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shard", required=True, help="the shard store that was exported")
    ap.add_argument("--export", required=True, help="the exaug export --format lerobot folder")
    ap.add_argument("--exaug-python", default=".venv/bin/python", help="a Python with exaug installed")
    ap.add_argument("--repo-id", default="local/exaug_check")
    ap.add_argument("--horizon", type=int, default=8, help="frames per delta_timestamps action chunk")
    ap.add_argument("--act-steps", type=int, default=2, help="training steps of a small ACT policy (0: none)")
    args = ap.parse_args()
    export = Path(args.export).resolve()

    tmp = Path(tempfile.mkdtemp(prefix="exaug-lerobot-check-"))
    atexit.register(shutil.rmtree, tmp, ignore_errors=True)  # on success and on the first mismatch
    # Offline, and the datasets cache in a scratch folder: nothing read from or written to the Hub's.
    os.environ.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", HF_HOME=str(tmp / "hf"))
    subprocess.run([args.exaug_python, "-c", DUMP, args.shard, str(export), str(tmp / "shard.npz")], check=True)

    import lerobot
    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sh = dict(np.load(tmp / "shard.npz"))
    attrs = json.loads(str(sh.pop("attrs")))
    n = len(sh["time"])
    ends = sh["episode_ends"].astype(int)
    starts = np.concatenate([[0], ends[:-1]])
    episode = np.searchsorted(ends, np.arange(n), side="right")
    print(f"lerobot {lerobot.__version__}, torch {torch.__version__}: {export} against {args.shard} "
          f"({n} frames, {len(ends)} episodes)")

    ds = LeRobotDataset(args.repo_id, root=export)
    fps = ds.meta.fps
    assert isinstance(fps, int) and fps == round(float(attrs["rate"])), (fps, attrs["rate"])
    assert len(ds) == n and ds.num_episodes == len(ends) and ds.meta.total_frames == n
    cam = ds.meta.features["observation.image"]["info"]["camera"]
    assert cam == attrs["camera"], "the camera with its mount"
    ok(f"LeRobotDataset loads it offline: fps {fps} (rate {attrs['rate']!r} Hz), {n} frames, "
       f"{len(ends)} episodes, robot_type {ds.meta.robot_type!r}, the camera with its mount")

    task = f"navigate: {attrs['dataset']} dataset seen by the {attrs['camera_name']} camera"
    f32 = np.float32
    for i in range(n):
        item = ds[i]
        e, a = int(episode[i]), int(starts[episode[i]])
        img = item["observation.image"]
        assert img.dtype == torch.float32 and tuple(img.shape) == (3,) + sh["image"].shape[1:3]
        assert np.array_equal((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), sh["image"][i]), i
        assert item["exaug.valid"].dtype == torch.bool and np.array_equal(item["exaug.valid"].numpy(), sh["valid"][i])
        assert np.array_equal(item["observation.state"].numpy(), sh["pose"][i].astype(f32)), i
        assert np.array_equal(item["action"].numpy(), sh["vel"][i].astype(f32)), i
        known = bool(np.isfinite(sh["cmd"][i]).all())
        assert bool(item["exaug.cmd_known"]) == known
        assert np.array_equal(item["exaug.cmd"].numpy(), sh["cmd"][i].astype(f32) if known else np.zeros(2, f32))
        assert np.array_equal(item["exaug.cloud"].numpy(), sh["cloud"][i]) and int(item["exaug.cloud_n"]) == sh["cloud_n"][i]
        assert bool(item["exaug.collision"]) == bool(sh["collision"][i])
        assert int(item["exaug.source_frame"]) == sh["source_frame"][i]
        assert float(item["timestamp"]) == f32(sh["time"][i] - sh["time"][a]), i
        assert (int(item["frame_index"]), int(item["episode_index"]), int(item["index"])) == (i - a, e, i)
        assert item["task"] == task, item["task"]
    ok(f"every frame equals the shard: image (CHW float in [0, 1], x255 = the shard's uint8), valid mask "
       f"(torch.bool), state, action, commands, padded cloud, time, indices, task {task!r}")

    H = args.horizon
    chunked = LeRobotDataset(args.repo_id, root=export, delta_timestamps={"action": [k / fps for k in range(H)]})
    loader = torch.utils.data.DataLoader(chunked, batch_size=8, num_workers=2, shuffle=False)
    seen = []
    for batch in loader:
        assert batch["observation.image"].shape[1:] == (3,) + sh["image"].shape[1:3]
        assert batch["action"].shape[1:] == (H, 2) and batch["action_is_pad"].shape[1:] == (H,)
        for j, i in enumerate(batch["index"].tolist()):
            end = int(ends[episode[i]])
            rows = np.minimum(np.arange(i, i + H), end - 1)  # lerobot pads with the episode's last row
            assert np.array_equal(batch["action"][j].numpy(), sh["vel"][rows].astype(f32)), i
            assert batch["action_is_pad"][j].tolist() == [i + k >= end for k in range(H)], i
            seen.append(i)
    assert sorted(seen) == list(range(n))
    ok(f"a 2-worker DataLoader batches it; delta_timestamps action chunks of {H} are the shard's next "
       f"velocities, padded exactly past each episode's end")

    st = ds.meta.stats
    assert tuple(st["observation.image"]["mean"].shape) == (3, 1, 1)
    px = sh["image"].reshape(-1, 3) / 255.0
    assert np.allclose(np.ravel(st["observation.image"]["mean"]), px.mean(axis=0), atol=1e-9)
    assert np.allclose(np.ravel(st["observation.image"]["std"]), px.std(axis=0), atol=1e-9)
    pose = sh["pose"].astype(f32).astype(np.float64)
    assert np.allclose(st["observation.state"]["mean"], pose.mean(axis=0))
    assert np.allclose(st["action"]["std"], sh["vel"].astype(f32).astype(np.float64).std(axis=0))
    assert int(st["action"]["count"][0]) == n
    ok("stats.json (what lerobot policies normalise with): image per channel in [0, 1], state, action")

    if args.act_steps:
        from lerobot.policies.act.configuration_act import ACTConfig
        from lerobot.policies.factory import make_policy, make_pre_post_processors

        cfg = ACTConfig(device="cpu", pretrained_backbone_weights=None, chunk_size=H, n_action_steps=H,
                        dim_model=64, n_heads=2, dim_feedforward=128, n_encoder_layers=1, n_decoder_layers=1)
        policy = make_policy(cfg, ds_meta=chunked.meta)
        assert sorted(cfg.input_features) == ["observation.image", "observation.state"], cfg.input_features
        pre, _post = make_pre_post_processors(cfg, dataset_stats=chunked.meta.stats)
        opt = torch.optim.Adam(policy.parameters(), 1e-4)
        batches = torch.utils.data.DataLoader(chunked, batch_size=8, num_workers=2, shuffle=True)
        losses = []
        for _step, batch in zip(range(args.act_steps), batches):
            loss, _ = policy.forward(pre(batch))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(round(float(loss.detach()), 3))
        assert all(np.isfinite(losses)), losses
        ok(f"an ACT policy from the dataset's metadata (inputs {sorted(cfg.input_features)}, normalised with "
           f"stats.json) trains {args.act_steps} steps: loss {losses}")
    print("lerobot check: OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
