"""GO Stanford reader: GNM-format trajectory folders of Ricoh Theta S images.

Two kinds of images exist and both are read:

* ``raw_dual``: the camera's raw stream, 1280x720, two circular fisheyes side by side.  As the
  official ExAug code does, each lens is cut out as a 560x560 square centred at (310, 321)
  (front) or (971, 321) (rear) and turned upright: the front crop 90 deg clockwise, the rear
  one 90 deg counter-clockwise.  Both lenses are kept by default (``lens: both``): the two
  upright crops side by side (front left), a dual-fisheye camera of twice the working width,
  which together see all around the robot.  ``lens: front`` keeps the front one only (as the
  paper does: the robot body occludes the rear one on the real robot), ``lens: rear`` the rear.
* ``cropped``: already-cut front-fisheye images (the GNM release of go_stanford).  Their
  camera is the source camera as given when it is not a dual fisheye; when the manifest gives
  the raw dual-fisheye camera, the cropped images are taken to be the official front crop,
  resized to the images' size.  They hold the front lens only: ``lens: both`` keeps it (a
  note in the report says so), ``lens: rear`` is refused.

Which kind is declared by the manifest (``image_kind``) or detected from the first image's
size (the raw camera's size means raw), and recorded in the store.
"""

from __future__ import annotations

from pathlib import Path

from exaug.pipeline.errors import InputError
from exaug.pipeline.manifests import DEFAULT_GS_LENS, GS_LENSES
from exaug.stages import ingest_gnm
from exaug.stages.ingest_common import Source, SourceRef, image_size

#: The official crop: 560x560 squares centred on each lens circle of the 1280x720 stream.
CROP = 560
LENS_CENTRES = {"front": (310, 321), "rear": (971, 321)}
#: Quarter turns clockwise that make each crop upright.
LENS_TURNS = {"front": 1, "rear": -1}
RAW_SIZE = (1280, 720)
#: The ``lens`` settings: one lens, or both side by side (the default); owned by the manifests.
LENS_CHOICES, DEFAULT_LENS = GS_LENSES, DEFAULT_GS_LENS


def list_sources(src: Path, options: dict, dataset: str = "") -> tuple[list[SourceRef], list[dict]]:
    return ingest_gnm.list_sources(src, options, dataset)


def count_frames(src: Path, ref: SourceRef, config: dict) -> int | None:
    return ingest_gnm.count_frames(src, ref, config)


def _upright(lens: str) -> list:
    cx, cy = LENS_CENTRES[lens]
    return [("crop", cx - CROP // 2, cy - CROP // 2, CROP, CROP), ("rotate90", LENS_TURNS[lens])]


def lens_ops(lens: str) -> list:
    """The official crop of ``lens`` (front or rear) from the raw frame, as geometric steps; for
    ``both``, the two upright crops side by side (the camera stays the dual fisheye)."""
    if lens == "both":
        return [("side_by_side", _upright("front"), _upright("rear"))]
    return [("lens", lens)] + _upright(lens)


def open_source(src: Path, ref: SourceRef, config: dict) -> Source:
    source = ingest_gnm.open_source(src, ref, config)
    options = config.get("options") or {}
    camera = config["camera"]
    lens = options.get("lens") or DEFAULT_LENS
    kind = options.get("image_kind") or "auto"
    is_dual = camera.get("model") == "dual_fisheye"
    raw_size = (camera["width"], camera["height"]) if is_dual else RAW_SIZE
    first = None
    if kind == "auto" or (kind == "cropped" and is_dual):
        # The first readable image header decides (a bad frame 0 alone must not sink the trajectory).
        error = None
        for k in range(min(source.n, 5)):
            try:
                first = image_size(source.encoded(k), "jpeg", source.image_file(k), k)
                break
            except InputError as e:
                error = error or e
        if first is None:
            raise InputError(error.file, f"{error.expected} (the image size decides raw dual-fisheye vs cropped; "
                             "set image_kind in the manifest to skip detection)", frame=error.frame,
                             frames=source.n) from None
    if kind == "auto":
        kind = "raw_dual" if first == tuple(raw_size) else "cropped"
        source.notes.append(f"image kind {kind} detected from the first image's size {first[0]}x{first[1]}")
    if kind == "raw_dual":
        if not is_dual:
            raise InputError(source.image_file(0), "a dual_fisheye source camera for raw Theta S frames (got model "
                             f"{camera.get('model')!r}); give theta_s_raw.yaml or set image_kind: cropped",
                             frames=source.n)
        source.image_ops = lens_ops(lens)
    else:
        if lens == "rear":
            raise InputError(source.image_file(0), "raw dual-fisheye frames for the rear lens; cropped GNM images "
                             "hold the front lens only", frames=source.n)
        if lens == "both":
            source.notes.append("lens both: cropped images hold the front lens only; it is kept")
            lens = "front"
        if is_dual:
            # The camera of the official front crop, at the size the images were saved.
            source.camera_ops = lens_ops("front") + [("resize", int(first[0]), int(first[1]))]
            source.image_size = (int(first[0]), int(first[1]))
    source.image_kind = kind
    source.extra["lens"] = lens
    return source

