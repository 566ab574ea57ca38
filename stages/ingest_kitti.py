"""KITTI odometry reader: ``sequences/XX/{image_2, calib.txt, times.txt}`` + ``poses/XX.txt``.

One partition per sequence.  The car's planar pose comes from the camera-0 pose [R | t] of
``poses/XX.txt`` (camera axes x right, y down, z forward, in frame 0's camera-0 coordinates):

    x = t_z,  y = -t_x,  yaw = atan2(-R[0, 2], R[2, 2])

(the camera's forward axis is R's third column; planar x forward = camera z, planar y left =
-camera x).  The robot base is therefore camera 0 projected onto the ground.  The colour
camera used (cam2) sits beside camera 0: its offset is read from P2 in ``calib.txt`` and becomes
part of the source camera's mount, with the intrinsics of P2 (the images are rectified: a
pinhole without distortion).  Velocities are finite differences of poses over ``times.txt``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from exaug.pipeline.errors import InputError
from exaug.pipeline.manifests import ManifestError, validate_camera
from exaug.stages.ingest_common import (
    FrameIssue,
    Source,
    SourceRef,
    image_size,
    is_hidden,
    parse_calib,
    read_frame_file,
    read_text_lines,
    validate_poses,
    validate_times,
)

IMAGE_DIR = "image_2"
CALIB = "calib.txt"
TIMES = "times.txt"


def _layout(src: Path) -> tuple[Path, Path]:
    """(sequences dir, poses dir) of a KITTI odometry tree rooted at ``src`` (``dataset/``)."""
    seq = src / "sequences"
    if not seq.is_dir():
        raise InputError(src, "a KITTI odometry tree with a sequences/ folder (sequences/XX/image_2, "
                         "calib.txt, times.txt) and poses/XX.txt", frames=0)
    return seq, src / "poses"


def list_sources(src: Path, options: dict, dataset: str = "") -> tuple[list[SourceRef], list[dict]]:
    """Sequences to ingest, and the ones refused (no ground-truth poses).

    By default every sequence with a pose file; sequences without one (11-21 in the release)
    are refused: returned in the second list with the reason, never ingested without poses.
    Explicitly requested sequences (``options["sequences"]``) must exist; one without a pose file
    becomes a partition that fails with that message.
    """
    seq_dir, pose_dir = _layout(src)
    present = sorted(p.name for p in seq_dir.iterdir() if p.is_dir() and not is_hidden(p.name))
    wanted = options.get("sequences")
    refused: list[dict] = []
    if wanted:
        refs = []
        for s in wanted:
            s = str(s)
            name = s if (seq_dir / s).is_dir() else s.zfill(2)
            if not (seq_dir / name).is_dir():
                raise InputError(seq_dir, f"sequence {s!r} (requested) as a folder; found {', '.join(present)}",
                                 frames=0)
            refs.append(SourceRef(f"seq-{name}", f"sequences/{name}"))
        return refs, refused
    refs = []
    for name in present:
        if (pose_dir / f"{name}.txt").is_file():
            refs.append(SourceRef(f"seq-{name}", f"sequences/{name}"))
        else:
            refused.append({"file": f"sequences/{name}", "reason": f"no ground-truth pose file poses/{name}.txt "
                            "(KITTI has poses only for 00-10); not ingested without poses"})
    return refs, refused


def cam2_from_p2(p2: np.ndarray) -> tuple[dict, np.ndarray]:
    """Intrinsics and cam2's position in camera 0's frame (x right, y down, z forward) from P2
    (checked by :func:`parse_calib`).

    P2 = K [I | t] for rectified images, so t = K^-1 P2[:, 3] and cam2's centre in camera-0
    coordinates is -t (sequence 00: about 6 cm to the left, i.e. x = -0.06 m).
    """
    P = p2.reshape(3, 4)
    K = P[:, :3]
    t = np.linalg.solve(K, P[:, 3])
    intr = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
    return intr, -t


def kitti_planar_pose(T: np.ndarray) -> np.ndarray:
    """(n, 3, 4) camera-0 poses -> (n, 3) planar [x, y, yaw]: x = t_z, y = -t_x, yaw = atan2(-R02, R22)."""
    x = T[:, 2, 3]
    y = -T[:, 0, 3]
    yaw = np.arctan2(-T[:, 0, 2], T[:, 2, 2])
    return np.stack([x, y, yaw], axis=1)


def count_frames(src: Path, ref: SourceRef, config: dict) -> int | None:
    """The frames of sequence ``ref`` (its image_2 files), to plan its partitions; None when they
    cannot be counted (:func:`open_source` then says why)."""
    try:
        seq_dir, _pose_dir = _layout(src)
        return len(_sequence_images(seq_dir / ref.rel.split("/")[-1] / IMAGE_DIR))
    except InputError:
        return None


def open_source(src: Path, ref: SourceRef, config: dict) -> Source:
    """One sequence ``ref`` of the KITTI odometry tree ``src`` as a :class:`Source`: its image_2
    PNGs, planar poses (n, 3) [x m, y m, yaw rad] in frame 0's ground frame, times (n,) s, and the
    cam2 camera of ``config["camera"]`` with calib.txt's intrinsics and mount offset.

    A bad file of the sequence as a whole (no frames, a gap in their numbering, no pose file, a
    line count that does not match the frames, a calibration that makes no camera) is an
    InputError; a bad pose or time line is that frame's :class:`FrameIssue`."""
    seq_dir, pose_dir = _layout(src)
    name = ref.rel.split("/")[-1]
    seq = seq_dir / name
    images = _sequence_images(seq / IMAGE_DIR)
    n = len(images)
    pose_file = pose_dir / f"{name}.txt"
    if not pose_file.is_file():
        raise InputError(pose_file, f"a ground-truth pose file for sequence {name} (KITTI has poses only for "
                         "00-10); refusing to ingest a sequence without poses", frames=n)
    calib = parse_calib(seq / CALIB, n)
    pose_lines, time_lines = _pose_and_time_lines(pose_file, seq / TIMES, n)
    T, issues = _parse_poses(pose_lines, pose_file)
    time, time_issues = _parse_times(time_lines, seq / TIMES)
    issues += time_issues
    pose = kitti_planar_pose(T)
    # a frame whose line already has an issue is not reported a second time for its NaN pose
    bad_pose = {i.frame for i in issues}
    issues += [i for i in validate_poses(pose, str(pose_file)) if i.frame not in bad_pose]
    issues += validate_times(time, str(seq / TIMES))
    camera, offset, notes = _cam2_camera(config["camera"], calib["P2"], images[0], ref, seq, n)

    def encoded(k: int) -> bytes:
        return read_frame_file(images[k], "a readable PNG file", k)

    return Source(
        rel=ref.rel, n=n, time=time, pose=pose, cmd=np.full((n, 2), np.nan), collision=np.zeros(n, bool),
        camera=camera, codec="png", encoded=encoded, image_file=lambda k: str(images[k]), vel=None,
        issues=issues, notes=notes,
        extra={"pose_file": f"poses/{name}.txt", "rate_from_times": _rate_from_times(time, n),
               "cam2_offset_from_cam0_m": offset, "intrinsics_from": f"{ref.rel}/{CALIB} P2"},
    )


def _sequence_images(img_dir: Path) -> list[Path]:
    """The sequence's frame files ``img_dir``/000000.png ... in frame order; InputError when there
    are none or their numbering has a gap (frame k must be file k: the poses and times are per line)."""
    images = sorted(p for p in img_dir.glob("*.png") if not is_hidden(p.name)) if img_dir.is_dir() else []
    n = len(images)
    if n == 0:
        raise InputError(img_dir, "colour frames image_2/000000.png ... (an empty sequence has nothing to "
                         "ingest)", frames=0)
    for k, p in enumerate(images):
        if p.stem != f"{k:06d}":
            raise InputError(p, f"frame files numbered without gaps, 000000.png ... ; expected {k:06d}.png here",
                             frame=k, frames=n)
    return images


def _pose_and_time_lines(pose_file: Path, times_file: Path, n: int) -> tuple[list[str], list[str]]:
    """The non-blank lines of the pose file and of times.txt; InputError unless each has one line
    per image (``n``)."""
    time_lines = read_text_lines(times_file, "the timestamps file times.txt (one time in s per frame)", n)
    pose_lines = read_text_lines(pose_file, "poses (12 floats per line)", n)
    time_lines = [ln for ln in time_lines if ln.strip()]
    pose_lines = [ln for ln in pose_lines if ln.strip()]
    if len(pose_lines) != n:
        raise InputError(pose_file, f"one pose line per image ({n} images in {IMAGE_DIR}/), got "
                         f"{len(pose_lines)} lines", frames=n)
    if len(time_lines) != n:
        raise InputError(times_file, f"one timestamp per image ({n} images in {IMAGE_DIR}/), got "
                         f"{len(time_lines)} lines", frames=n)
    return pose_lines, time_lines


def _parse_poses(pose_lines: list[str], pose_file: Path) -> tuple[np.ndarray, list[FrameIssue]]:
    """(n, 3, 4) camera-0 poses [R | t] (frame 0's camera-0 axes, m) of the pose file's lines, NaN
    where a line is not 12 finite numbers, and one FrameIssue per such line."""
    issues: list[FrameIssue] = []
    T = np.full((len(pose_lines), 3, 4), np.nan)
    for k, line in enumerate(pose_lines):
        parts = line.split()
        if len(parts) != 12:
            issues.append(FrameIssue(str(pose_file), k, f"12 values (a 3x4 pose row by row), got {len(parts)}"))
            continue
        try:
            m = np.array([float(v) for v in parts]).reshape(3, 4)
        except ValueError:
            issues.append(FrameIssue(str(pose_file), k, f"12 numbers (a 3x4 pose), got {line.strip()[:80]!r}"))
            continue
        if not np.isfinite(m).all():
            # NaN/inf anywhere in [R | t]: the planar pose uses only some entries, so check them all.
            issues.append(FrameIssue(str(pose_file), k, f"a finite 3x4 pose [R | t], got {line.strip()[:80]!r}"))
            continue
        T[k] = m
    return T, issues


def _parse_times(time_lines: list[str], times_file: Path) -> tuple[np.ndarray, list[FrameIssue]]:
    """(n,) float64 frame times [s] of times.txt's lines, NaN where a line is not one number, and
    one FrameIssue per such line."""
    issues: list[FrameIssue] = []
    time = np.full(len(time_lines), np.nan)
    for k, line in enumerate(time_lines):
        parts = line.split()
        try:
            if len(parts) != 1:
                raise ValueError
            time[k] = float(parts[0])
        except ValueError:
            issues.append(FrameIssue(str(times_file), k, f"one number (seconds) per line, got {line.strip()[:80]!r}"))
    return time, issues


#: Camera manifest keys of the other models, dropped from cam2's camera (a rectified pinhole).
_NON_PINHOLE_KEYS = ("k4", "alpha", "beta", "xi", "cx_rear", "cy_rear", "lens_roll", "max_theta", "lens_radius",
                     "slopes", "widths", "sx", "sy", "ox", "oy")


def _cam2_camera(manifest_camera: dict, p2: np.ndarray, first_image: Path, ref: SourceRef, seq: Path,
                 n: int) -> tuple[dict, list[float], list[str]]:
    """The source camera: cam2 as a distortion-free pinhole with P2's intrinsics (``p2``, 12 values
    from calib.txt), the size of the first frame, the manifest camera's height and orientation.

    Returns (camera, offset, notes): ``offset`` is cam2's position relative to camera 0 in robot
    axes (x forward, y left, z up) [m], which replaces the manifest mount's x and y (a note says so
    when they differ by over 1 cm).  InputError when the result is not a valid camera (the values
    came from calib.txt: bad input of this sequence, not a manifest error)."""
    try:  # a bounded read of a regular file (read_frame_file); a bad first frame is that frame's issue
        w, h = image_size(read_frame_file(first_image, "a readable PNG file", 0), "png", str(first_image), 0)
    except InputError:
        w, h = manifest_camera["width"], manifest_camera["height"]
    intr, c2 = cam2_from_p2(p2)
    camera = dict(manifest_camera)
    camera.update(model="pinhole", width=int(w), height=int(h), k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0, **intr)
    for key in _NON_PINHOLE_KEYS:
        camera.pop(key, None)
    mount = camera.get("mount") or {}
    xyz = list(mount.get("xyz", [0.0, 0.0, 0.0]))
    # The manifest gives camera 0's height above the road; cam2's offset from camera 0, turned from
    # camera axes (x right, y down, z forward) into robot axes (x forward, y left, z up).
    offset = [float(c2[2]), float(-c2[0]), float(-c2[1])]
    camera["mount"] = {"xyz": [0.0 + offset[0], 0.0 + offset[1], float(xyz[2]) + offset[2]],
                       "rpy": list(mount.get("rpy", [0.0, 0.0, 0.0]))}
    try:
        camera = validate_camera(camera, file=f"{ref.rel}/{CALIB}")
    except ManifestError as e:  # the values came from calib.txt: bad input of this sequence, not a manifest
        raise InputError(seq / CALIB, f"a calibration that makes a valid camera: {e.key}: {e.expected}",
                         frames=n) from None
    notes = []
    if abs(float(xyz[1]) - offset[1]) > 0.01 or abs(float(xyz[0]) - offset[0]) > 0.01:
        notes.append(f"camera manifest mount xy {xyz[:2]} replaced by cam2's offset from camera 0 in calib.txt "
                     f"({offset[0]:.4f}, {offset[1]:.4f}) m: the robot base is camera 0 on the ground")
    return camera, offset, notes


def _rate_from_times(time: np.ndarray, n: int) -> float | None:
    """The recording rate [Hz] of the (n,) frame times [s]: 1 / the median positive step; None for
    one frame or no positive step."""
    dt = np.diff(time)
    return 1.0 / float(np.median(dt[np.isfinite(dt) & (dt > 0)])) if n > 1 and np.any(dt > 0) else None
