"""Corrupt images and calibrations are caught: a JPEG damaged in its middle (SOI and EOI intact),
in a GNM folder or a RECON file, NaN/inf in a KITTI pose's rotation, and a singular or non-finite
P2, each in both --on-error modes (fail: an InputError naming file and frame, exit 1; skip: the
frame or sequence counted as skipped)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import yaml
from click.testing import CliRunner
from fixtures_formats import KITTI_00_CALIB, frame_image, write_gnm_traj, write_kitti, write_recon
from test_ingest_errors import CAR, KCAM, KSIZE, ROBOT, N, _rewrite_images, cam

from exaug.pipeline.errors import InputError
from exaug.pipeline.runner import run_stage
from exaug.pipeline.stores import EpisodeStore
from exaug.stages.ingest import stage_from_args
from exaug.stages.ingest_common import decode_rgb


def damage_scan(jpeg: bytes) -> bytes:
    """The JPEG with 64 bytes zeroed in the middle of its entropy-coded segment (a lost block of
    a file) and then two bytes there flipped into a stray marker (FF C4); SOI, the tables, SOS
    and EOI stay intact, so only a decoder that reads the data can tell.  (Damage libjpeg
    notices; a flipped coefficient bit changes one 8x8 block and no JPEG decoder can see it.)"""
    sos = jpeg.index(b"\xff\xda")
    start = sos + 2 + int.from_bytes(jpeg[sos + 2:sos + 4], "big")
    mid = (start + len(jpeg) - 2) // 2
    b = bytearray(jpeg)
    b[mid - 32:mid + 32] = bytes(64)
    b[mid:mid + 2] = b"\xff\xc4"
    out = bytes(b)
    assert out[:2] == b"\xff\xd8" and out[-2:] == b"\xff\xd9" and len(out) == len(jpeg)
    return out


def gnm_damaged_jpeg(tmp):
    t = write_gnm_traj(tmp, "t0", frames=N)
    p = t["dir"] / "5.jpg"
    p.write_bytes(damage_scan(p.read_bytes()))
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "5.jpg", 5, False, 1


def recon_damaged_jpeg(tmp):
    fx = write_recon(tmp, frames=N)
    _rewrite_images(fx["path"], lambda j: j[:3] + [damage_scan(j[3])] + j[4:])
    return "recon", cam(80, 60), ROBOT, 4.0, {}, fx["path"].name, 3, False, 1


def huge_header(data: bytes, w: int = 30000, h: int = 30000) -> bytes:
    """The image with its header (JPEG SOF / PNG IHDR) claiming w x h pixels; the pixels unchanged.
    A decoder would allocate for the claim (2.5 GB RGB for 30000^2) before finding the data short."""
    b = bytearray(data)
    if data.startswith(b"\x89PNG"):
        b[16:20], b[20:24] = w.to_bytes(4, "big"), h.to_bytes(4, "big")
        return bytes(b)
    i = 2
    while b[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(b[i + 2:i + 4], "big")
    b[i + 5:i + 7], b[i + 7:i + 9] = h.to_bytes(2, "big"), w.to_bytes(2, "big")
    return bytes(b)


def gnm_huge_jpeg_header(tmp):
    t = write_gnm_traj(tmp, "t0", frames=N)
    p = t["dir"] / "5.jpg"
    p.write_bytes(huge_header(p.read_bytes()))
    return "gnm", cam(64, 48), ROBOT, 4.0, {}, "5.jpg", 5, False, 1


def kitti_huge_png_header(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    p = fx["seq_dir"] / "image_2" / "000003.png"
    p.write_bytes(huge_header(p.read_bytes()))
    return "kitti", KCAM, CAR, None, {}, "000003.png", 3, False, 1


def _edit_pose(fx, k: int, index: int, value: str):
    lines = fx["pose_file"].read_text().splitlines()
    parts = lines[k].split()
    parts[index] = value
    lines[k] = " ".join(parts)
    fx["pose_file"].write_text("\n".join(lines) + "\n")


def kitti_nan_rotation(tmp):
    """NaN in R[1, 1], an entry the planar pose (x = t_z, y = -t_x, yaw from R02, R22) never reads."""
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    _edit_pose(fx, 4, 5, "nan")
    return "kitti", KCAM, CAR, None, {}, "00.txt", 4, False, 1


def kitti_inf_rotation(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    _edit_pose(fx, 2, 2, "inf")
    return "kitti", KCAM, CAR, None, {}, "00.txt", 2, False, 1


def _edit_p2(fx, values):
    lines = [ln for ln in KITTI_00_CALIB.splitlines() if not ln.startswith("P2:")]
    (fx["seq_dir"] / "calib.txt").write_text("\n".join(lines + ["P2: " + " ".join(values)]) + "\n")


def kitti_singular_p2(tmp):
    write_kitti(tmp, seq="00", frames=N, size=KSIZE)
    fx = write_kitti(tmp, seq="01", frames=N, size=KSIZE)
    _edit_p2(fx, ["0"] * 12)
    return "kitti", KCAM, CAR, None, {}, "calib.txt", None, True, 2


def kitti_nonfinite_p2(tmp):
    fx = write_kitti(tmp, frames=N, size=KSIZE)
    p2 = [ln for ln in KITTI_00_CALIB.splitlines() if ln.startswith("P2:")][0].split()[1:]
    p2[0] = "nan"  # fx
    _edit_p2(fx, p2)
    return "kitti", KCAM, CAR, None, {}, "calib.txt", None, True, 1


CASES = [gnm_damaged_jpeg, recon_damaged_jpeg, gnm_huge_jpeg_header, kitti_huge_png_header, kitti_nan_rotation,
         kitti_inf_rotation, kitti_singular_p2, kitti_nonfinite_p2]


def _stage(case, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    fmt, camera, robot, rate, opts, where, frame, whole, sources = case(src)
    st = stage_from_args(fmt, src, tmp_path / "out.zarr", camera, robot, rate, options=opts,
                         params={"min_episode_frames": 2})
    return st, where, frame, whole, sources


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_fail_mode_names_file_and_frame(case, tmp_path):
    st, where, frame, _whole, _n = _stage(case, tmp_path)
    with pytest.raises(InputError) as ei:
        run_stage(st, on_error="fail", progress=False)
    msg = str(ei.value)
    assert where in msg and "\n" not in msg
    if frame is not None:
        assert ei.value.frame == frame and f"frame {frame}" in msg
    assert not (tmp_path / "out.zarr").exists()


@pytest.mark.parametrize("case", CASES, ids=[c.__name__ for c in CASES])
def test_skip_mode_counts_it_as_skipped(case, tmp_path):
    st, where, frame, whole, n_sources = _stage(case, tmp_path)
    rep = run_stage(st, on_error="skip", progress=False).report
    bad = [s for s in rep["skipped"] if s["kind"] == "bad_input"]
    assert len(bad) == 1, rep["skipped"]
    assert where in bad[0]["file"] or where in bad[0]["reason"]
    c = rep["counts"]
    assert c["frames_in"] == c["frames_out"] + c["frames_skipped"]
    store = EpisodeStore(tmp_path / "out.zarr")
    if whole:
        assert c["sources_skipped"] == 1 and store.n_frames == N * (n_sources - 1)
    else:
        assert bad[0]["frame"] == frame and c["frames_bad"] == 1 and store.n_frames == N - 1
        assert frame not in store.data["source_frame"][:].tolist()


def test_cli_damaged_jpeg_exit_1_and_singular_p2_is_bad_input_not_bad_manifest(tmp_path):
    from exaug.cli import main

    src = tmp_path / "gnm"
    src.mkdir()
    gnm_damaged_jpeg(src)
    cam_file = tmp_path / "cam.yaml"
    cam_file.write_text(yaml.safe_dump(cam(64, 48)))
    robot_file = tmp_path / "robot.yaml"
    robot_file.write_text(yaml.safe_dump({"radius": 0.25, "v_max": 2.0, "w_max": 1.5}))
    r = CliRunner().invoke(main, ["ingest", "--format", "gnm", "--src", str(src), "--out", str(tmp_path / "g.zarr"),
                                  "--camera", str(cam_file), "--robot", str(robot_file), "--rate", "4"])
    assert r.exit_code == 1 and "5.jpg frame 5" in r.output and "Corrupt JPEG data" in r.output, r.output
    assert "Traceback" not in r.output

    ksrc = tmp_path / "kitti"
    ksrc.mkdir()
    kitti_nonfinite_p2(ksrc)
    kcam = tmp_path / "kcam.yaml"
    kcam.write_text(yaml.safe_dump(KCAM))
    args = ["ingest", "--format", "kitti", "--src", str(ksrc), "--out", str(tmp_path / "k.zarr"), "--camera",
            str(kcam), "--min-episode-frames", "2"]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 1 and "calib.txt" in r.output and "bad manifest" not in r.output, r.output
    assert "Traceback" not in r.output


def test_an_intact_image_decodes_as_before_and_damage_is_not_silent():
    img = frame_image(3, (80, 60))
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    data = buf.tobytes()
    ref = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(decode_rgb(data, "jpeg", "f.jpg", 0, size=(80, 60)), ref)
    with pytest.raises(InputError, match="damaged data"):
        decode_rgb(damage_scan(data), "jpeg", "f.jpg", 0, size=(80, 60))
    with pytest.raises(InputError, match="80x60"):
        decode_rgb(data, "jpeg", "f.jpg", 0, size=(64, 48))


def test_velodyne_truth_reads_calib_through_the_same_checked_parser(tmp_path):
    from exaug.stages.depth import read_kitti_calib

    fx = write_kitti(tmp_path, frames=2, size=KSIZE)
    c = read_kitti_calib(fx["seq_dir"] / "calib.txt")
    assert c["P2"].shape == (3, 4) and c["Tr"].shape == (4, 4)
    _edit_p2(fx, ["0"] * 12)
    with pytest.raises(InputError, match="singular"):
        read_kitti_calib(fx["seq_dir"] / "calib.txt")


@pytest.mark.parametrize("codec", ["jpeg", "png"])
def test_a_header_claiming_a_huge_image_is_refused_before_anything_is_decoded(codec, monkeypatch):
    """Memory stays bounded by the expected size: a 60000^2 claim (10 GB as RGB) never reaches the
    decoder, with or without an expected size (the first frame of a source sets it)."""
    import exaug.stages.ingest_common as ic

    img = frame_image(1, (64, 48))
    ok, buf = cv2.imencode(".jpg" if codec == "jpeg" else ".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    data = huge_header(buf.tobytes(), 60000, 60000)
    monkeypatch.setattr(ic, "imdecode_messages", lambda *a: pytest.fail("the decoder was called"))
    with pytest.raises(InputError, match="header declaring 60000x60000") as ei:
        decode_rgb(data, codec, "f.img", 7)
    assert "f.img" in str(ei.value) and ei.value.frame == 7
    with pytest.raises(InputError, match="64x48 px .*declaring 60000x60000"):
        decode_rgb(data, codec, "f.img", 7, size=(64, 48))
    with pytest.raises(InputError, match="header declaring 60000x60000"):
        ic.image_size(data, codec, "f.img", 0)
