"""The training coverage mask: recorded in the run folder at training, applied by the closed-loop
policy and the offline evaluation; an old run folder without it still loads."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from exaug.navigation.trained_policy import TrainedPolicy
from exaug.trainer import train as tr
from exaug.trainer.synthetic import write_synthetic_shard


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("mask")
    # the lens covers the left half of every frame and the top-right quarter of a third of them
    v = np.zeros((60, 16, 32), bool)
    v[:, :, :16] = True
    v[::3, :8, 16:] = True
    gs = write_synthetic_shard(d / "gs.zarr", dataset="gs", episodes=3, frames=20, size=(32, 16), seed=1, valid=v)
    cfg = {"out": str(d / "run"), "shards": [str(gs)], "steps": 2, "batch_size": 4, "image_size": [32, 16],
           "model": {"width": 0.25, "hidden": 16}, "workers": 0, "log_every": 1, "checkpoint_every": 2}
    return tr.train(cfg, progress=False)


def test_training_records_the_coverage_mask_and_the_conditioning(run):
    import cv2

    png = cv2.imread(str(run / tr.MASK_FILE), cv2.IMREAD_GRAYSCALE)
    want = np.zeros((16, 32), bool)
    want[:, :16] = True  # covered in every frame; the top-right quarter in a third: below 0.5
    np.testing.assert_array_equal(png == 255, want)
    ck = torch.load(run / "model.pt", weights_only=True)
    np.testing.assert_array_equal(ck["input_mask"].numpy(), want)
    c = ck["conditioning"]
    assert c["n_steps"] == 8 and c["radius"] == [0.0, 1.0] and c["w_limit"] == [0.5, 1.5]
    (s,) = c["stores"]
    assert s["dataset"] == "gs" and s["reach"] == pytest.approx(s["v_max"] * s["dt"] * 8)
    assert json.loads((run / "train.json").read_text())["input_mask_coverage"] == pytest.approx(0.5)


def test_the_policy_multiplies_its_inputs_by_the_mask_and_an_old_run_folder_has_none(run, tmp_path):
    img = np.full((16, 32, 3), 200, np.uint8)
    pol = TrainedPolicy(run)
    out = pol.prepare(img)
    assert (out[:, :16] == 200).all() and (out[:, 16:] == 0).all()
    assert (TrainedPolicy(run, mask=False).prepare(img) == 200).all()
    assert pol.trained["stores"][0]["dataset"] == "gs" and pol.describe()["input_mask"] == 0.5
    # a run folder written before the mask: it loads, and nothing is masked or checked
    old = tmp_path / "old"
    old.mkdir()
    ck = torch.load(run / "model.pt", weights_only=True)
    del ck["input_mask"], ck["conditioning"]
    torch.save(ck, old / "model.pt")
    legacy = TrainedPolicy(old)
    assert legacy.mask is None and legacy.trained is None and (legacy.prepare(img) == 200).all()


def test_mask_inputs_trains_on_the_masked_images_only(run):
    """With ``mask_inputs`` the loss cannot see a pixel outside the coverage mask (inference blanks
    it); without, it can."""
    from exaug.trainer.dataset import collate
    from exaug.trainer.loading import load_policy

    model, _ = load_policy(run)
    cfg = {**json.loads((run / "config.json").read_text()), "mask_inputs": True}
    ds = tr.make_dataset(cfg, 8)
    b = collate([ds[i] for i in range(4)])
    mask = torch.load(run / "model.pt", weights_only=True)["input_mask"]  # (h, w) bool
    noisy = dict(b)
    for k in ("image_c", "image_g"):
        noisy[k] = b[k].clone()
        noisy[k][..., ~mask] = 255  # outside the mask only
    masked = [tr.loss_terms(model, x, cfg, torch.device("cpu"), mask)["loss"].item() for x in (b, noisy)]
    plain = [tr.loss_terms(model, x, cfg, torch.device("cpu"))["loss"].item() for x in (b, noisy)]
    assert masked[0] == masked[1] and plain[0] != plain[1]
