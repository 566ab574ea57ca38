"""Typed, validated YAML manifests: datasets, cameras, robots and runs.

Every manifest is a YAML mapping.  Paths inside a manifest are relative to the
manifest's own folder (so a manifest tree can be moved or cloned anywhere and its
caches stay valid: fingerprints never contain absolute paths).

A bad manifest raises :class:`ManifestError`, whose message names the file, the key
(dotted, e.g. ``mount.xyz``) and what was expected.  The CLI turns it into one line
on stderr and exit code 2.

Layout of each kind::

    # manifests/cameras/NAME.yaml
    model: pinhole | kannala_brandt | ucm | eucm | double_sphere
           | equirectangular | dual_fisheye | learned
    width: 128            # px
    height: 128
    fx: .. fy: .. cx: .. cy: ..        # px, pixel centres at integers
    <model parameters>                 # see CAMERA_MODEL_PARAMS
    mount: {xyz: [x, y, z], rpy: [roll, pitch, yaw]}   # m, rad; camera body
           # frame (x forward, y left, z up) in the robot frame.  The optical
           # frame (x right, y down, z forward) follows from it (cameras.py).

    # manifests/robots/NAME.yaml
    radius: 0.2   v_max: 0.5   w_max: 1.0     # m, m/s, rad/s

    # manifests/datasets/NAME.yaml
    format: kitti | recon | gs | gnm
    source: PATH          # the dataset's native layout
    rate: 3.0             # Hz, where the files do not say (RECON, GNM)
    robot: ../robots/X.yaml     (or an inline mapping)
    camera: ../cameras/X.yaml   (or an inline mapping): the source camera + mount
    synth: {seed: 0, episodes: 2, frames: 40}   # optional: generate `source`

    # manifests/runs/NAME.yaml
    out: ../../out/NAME
    datasets: [../datasets/A.yaml, ...]
    target_cameras: [../cameras/B.yaml, ...]
    depth: {estimator: gt}
    params: {ingest: {...}, render: {...}, ...}
"""

from __future__ import annotations

import copy
import math
import numbers
import re
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any, Callable

import yaml

from exaug.pipeline.errors import StoreError


class ManifestError(Exception):
    """A manifest is malformed.  ``str(err)`` is the user-facing message."""

    def __init__(self, file: str | Path | None, key: str | None, expected: str):
        self.file = str(file) if file is not None else "<inline>"
        self.key = key
        self.expected = expected
        where = f"{self.file}: " + (f"key '{key}': " if key else "")
        super().__init__(where + expected)

    def __reduce__(self):  # picklable across worker processes (a pool cannot rebuild it from args)
        return (ManifestError, (self.file, self.key, self.expected))


# ----------------------------------------------------------------------------
# A small typed-schema validator.  Each kind of manifest is a dict of Field.


@dataclass(frozen=True)
class Field:
    kind: str  # "float", "int", "str", "bool", "path", "list[float]", "mapping", "any", "choice"
    required: bool = False
    default: Any = None
    choices: tuple = ()
    check: Callable[[Any], str | None] | None = None  # returns an error text or None
    length: int | None = None  # for list kinds
    must_exist: bool = True  # for paths
    schema: dict | None = None  # for "mapping": the nested mapping's own fields (defaults filled in)


def _positive(x):
    return None if x > 0 else f"a positive number, got {x!r}"


def _non_negative(x):
    return None if x >= 0 else f"a non-negative number, got {x!r}"


def _finite(x):
    return None if math.isfinite(x) else f"a finite number, got {x!r}"


_SAFE_NAME = re.compile(r"[A-Za-z0-9_.-]+")


def name_problem(name) -> str | None:
    """Why ``name`` may not name an output folder, a file or a config key (None: it may).

    Letters, digits, ``_ . -`` only, not starting with ``.``: no ``/`` or ``..`` (nothing is
    written outside ``out``) and no newline or ``:`` (no line is injected into a YAML config)."""
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or name.startswith("."):
        return ("expected a name of letters, digits, '_', '.' and '-' not starting with '.' "
                f"(it names output folders), got {name!r}")
    return None


def check_name(name: str, file, key: str) -> str:
    """A dataset/camera ``name`` becomes a folder or file name under a run's ``out``: see :func:`name_problem`."""
    err = name_problem(name)
    if err:
        raise ManifestError(file, key, err)
    return name


def stored_name(attrs: dict, key: str, store, default: str) -> str:
    """The name attribute ``key`` of a store (``dataset``, ``camera_name``), where it becomes a path or a
    config line.  A store's attributes are untrusted (it may come from elsewhere, or from an exaug that
    did not check its ``--name``), so they pass the manifest's rule, :func:`name_problem`; a bad one is
    :class:`~exaug.pipeline.errors.StoreError` naming the store and the attribute."""
    name = attrs.get(key)
    name = default if name is None else name
    err = name_problem(name)
    if err:
        raise StoreError(f"{store}: attribute '{key}': {err}; re-ingest it with a valid --name")
    return name


def _type_error(kind: str, value: Any) -> str:
    msg = f"expected {kind}, got {type(value).__name__} {value!r}"
    if isinstance(value, str) and ("number" in kind or "integer" in kind):
        try:
            if not math.isfinite(float(value)):
                return msg
        except ValueError:
            return msg
        # YAML 1.1 (PyYAML) reads 1e9 or 1.0e9 as a string: a float needs a dot and a signed exponent.
        msg += (f" (YAML reads {value} as a string, not a number: write it with a dot and a signed exponent, "
                "e.g. 1.0e+9, or in full)")
    return msg


def _coerce(file, key, f: Field, value, base: Path):
    k = f.kind
    if k == "any" or k == "mapping":
        if k == "mapping" and not isinstance(value, dict):
            raise ManifestError(file, key, _type_error("a mapping", value))
        if f.schema is not None:
            value = validate(value, f.schema, file, base, key + ".")
        if f.check is not None:
            err = f.check(value)
            if err:
                raise ManifestError(file, key, "expected " + err)
        return value
    if k == "bool":
        if not isinstance(value, bool):
            raise ManifestError(file, key, _type_error("true or false", value))
        return value
    if k == "int":
        # numbers.Integral: settings built in code may hold numpy integers
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ManifestError(file, key, _type_error("an integer", value))
        out = int(value)
    elif k == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ManifestError(file, key, _type_error("a number", value))
        out = float(value)
        err = _finite(out)
        if err:
            raise ManifestError(file, key, "expected " + err)
    elif k == "str" or k == "choice":
        if not isinstance(value, str):
            raise ManifestError(file, key, _type_error("a string", value))
        out = value
        if k == "choice" and value not in f.choices:
            raise ManifestError(file, key, f"expected one of {', '.join(f.choices)}, got {value!r}")
    elif k == "path":
        if not isinstance(value, str):
            raise ManifestError(file, key, _type_error("a path string", value))
        out = (base / value).resolve() if not Path(value).is_absolute() else Path(value)
        if f.must_exist and not out.exists():
            raise ManifestError(file, key, f"expected an existing path, {value!r} ({out}) does not exist")
    elif k == "list[float]" or k == "list[str]" or k == "list[path]":
        if not isinstance(value, list):
            raise ManifestError(file, key, _type_error("a list", value))
        if f.length is not None and len(value) != f.length:
            raise ManifestError(file, key, f"expected a list of {f.length} values, got {len(value)}")
        inner = Field(k[5:-1], must_exist=f.must_exist)
        out = [_coerce(file, f"{key}[{i}]", inner, v, base) for i, v in enumerate(value)]
    else:  # pragma: no cover - schema bug
        raise AssertionError(k)
    if f.check is not None:
        err = f.check(out)
        if err:
            raise ManifestError(file, key, "expected " + err)
    return out


def validate(data: Any, schema: dict[str, Field], file, base: Path, prefix: str = "") -> dict:
    """Check ``data`` against ``schema``; return a new dict with defaults filled in."""
    if not isinstance(data, dict):
        raise ManifestError(file, prefix.rstrip(".") or None, _type_error("a mapping", data))
    unknown = sorted(set(data) - set(schema))
    if unknown:
        raise ManifestError(
            file, prefix + str(unknown[0]), f"unknown key; expected one of {', '.join(sorted(schema))}"
        )
    out = {}
    for name, f in schema.items():
        key = prefix + name
        if name not in data or data[name] is None:
            if f.required:
                raise ManifestError(file, key, f"missing required key ({f.kind})")
            # a copy: a caller that edits its settings must not edit the schema's default
            out[name] = validate({}, f.schema, file, base, key + ".") if f.schema is not None \
                else copy.deepcopy(f.default)
            continue
        out[name] = _coerce(file, key, f, data[name], base)
    return out


# ----------------------------------------------------------------------------
# The manifests exaug ships (package data exaug.manifests)

#: The source camera and robot each dataset format is recorded with when no manifest names one:
#: the shipped manifests of the embedded synthetic datasets (GNM-format data has no default).
DEFAULT_SOURCE_CAMERA = {"gs": "theta_s_raw.yaml", "recon": "recon_elp_640.yaml", "kitti": "kitti_00_cam2.yaml"}
DEFAULT_SOURCE_ROBOT = {"gs": "turtlebot2.yaml", "recon": "jackal.yaml", "kitti": "kitti_car.yaml"}
#: The paper's three target cameras (narrow, wide, spherical FoV), as shipped manifests.
PAPER_TARGET_CAMERAS = ("realsense_d435i.yaml", "elp_fisheye.yaml", "theta_s_spherical.yaml")
#: The held-out evaluation camera of Table I[a] (the Vizbot's spherical camera): the fidelity
#: table also reports how much of it renders cover, per dataset.
EVAL_CAMERA = "vizbot_spherical.yaml"


def shipped_manifest(kind: str, name: str) -> Path:
    """The path of a manifest shipped with exaug: ``kind`` is cameras, robots or datasets.

    Resolved through the installed package (``exaug.manifests``), never relative to a
    module file, so a plain ``pip install`` finds the same files as a checkout."""
    path = Path(str(files("exaug.manifests").joinpath(kind, name)))
    if not path.is_file():
        raise ManifestError(path, None, f"expected the {kind[:-1]} manifest {name!r} shipped with exaug; "
                            "it is missing from the installation")
    return path


def default_source_camera(fmt: str) -> dict:
    """The shipped source camera of dataset format ``fmt`` (gs, recon, kitti)."""
    if fmt not in DEFAULT_SOURCE_CAMERA:
        raise ManifestError(None, "camera", f"format {fmt} has no default source camera: give a camera manifest")
    return load_camera(shipped_manifest("cameras", DEFAULT_SOURCE_CAMERA[fmt]))


def default_source_robot(fmt: str) -> dict:
    """The shipped robot of dataset format ``fmt`` (gs, recon, kitti)."""
    if fmt not in DEFAULT_SOURCE_ROBOT:
        raise ManifestError(None, "robot", f"format {fmt} has no default robot: give a robot manifest")
    return load_robot(shipped_manifest("robots", DEFAULT_SOURCE_ROBOT[fmt]))


class _DuplicateKey(yaml.constructor.ConstructorError):
    def __init__(self, key, first, again):
        self.key, self.first, self.again = key, first, again
        super().__init__(problem=f"duplicate key {key!r}", problem_mark=again)


class StrictLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a mapping giving one key twice (PyYAML keeps the last one
    silently, which hides a mistake: two ``rate:`` lines, a pasted block)."""


def _construct_checked_map(loader: StrictLoader, node: yaml.MappingNode):
    seen = {}
    for key_node, _value in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue  # '<<: *base' entries may be overridden by design
        key = loader.construct_object(key_node, deep=True)
        try:
            if key in seen:
                raise _DuplicateKey(key, seen[key], key_node.start_mark)
        except TypeError:
            continue  # an unhashable key: SafeConstructor reports it
        seen[key] = key_node.start_mark
    yield from loader.construct_yaml_map(node)


StrictLoader.add_constructor("tag:yaml.org,2002:map", _construct_checked_map)


def read_yaml(path: str | Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise ManifestError(path, None, "expected a manifest file; it does not exist")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ManifestError(path, None, f"expected a readable manifest file: {e.strerror}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ManifestError(path, None, f"expected a UTF-8 text (YAML) file; byte {raw[e.start]:#04x} at offset "
                            f"{e.start} is not UTF-8 (a binary or wrongly encoded file?)") from None
    try:
        return yaml.load(text, Loader=StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKey as e:
        raise ManifestError(path, str(e.key), f"expected each key once in a mapping; given at line {e.first.line + 1} "
                            f"and again at line {e.again.line + 1}") from None
    except yaml.reader.ReaderError as e:
        code = e.character if isinstance(e.character, int) else ord(e.character)
        raise ManifestError(path, None, f"expected YAML text; character #x{code:04x} at offset {e.position} "
                            "is not allowed in YAML (a binary file?)") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ManifestError(path, None, f"expected valid YAML{at}: {getattr(e, 'problem', e)}") from None


# ----------------------------------------------------------------------------
# Cameras

MOUNT_SCHEMA = {
    "xyz": Field("list[float]", default=[0.0, 0.0, 0.0], length=3),
    "rpy": Field("list[float]", default=[0.0, 0.0, 0.0], length=3),
}

_INTRINSICS = ("fx", "fy", "cx", "cy")

#: Per model: (required parameters, optional parameters with defaults).
CAMERA_MODEL_PARAMS: dict[str, tuple[tuple[str, ...], dict[str, Any]]] = {
    "pinhole": (_INTRINSICS, {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0}),
    # max_theta (rad): largest incidence the lens sees; lens_radius (px along u): the
    # lens circle.  Both optional (None: the whole monotone range of the polynomial).
    "kannala_brandt": (_INTRINSICS, {"k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0,
                                     "max_theta": None, "lens_radius": None}),
    "ucm": (_INTRINSICS + ("alpha",), {}),
    "eucm": (_INTRINSICS + ("alpha", "beta"), {}),
    "double_sphere": (_INTRINSICS + ("xi", "alpha"), {}),
    # 360 x 180 deg over the image: u = fx * azimuth + cx, v = fy * asin(y / |P|) + cy.
    # Defaults fx = W / 2pi, fy = H / pi, cx = W/2 - 0.5, cy = H/2 - 0.5 (a crop or resize
    # of the full panorama sets them explicitly).
    "equirectangular": ((), {"fx": None, "fy": None, "cx": None, "cy": None}),
    # Two Kannala-Brandt lenses back to back in one image.  fx fy cx cy are the
    # front lens (full-image px); the rear lens has the same focal length and
    # distortion, centred at (cx_rear, cy_rear) (default: cx + width/2, cy).
    # lens_roll (rad) is how far the front lens image must be turned *clockwise* on
    # screen to stand upright (the raw Theta S stream: +pi/2); lens_roll_rear the same
    # for the rear lens (default -lens_roll: the Theta S rear lens needs a
    # counter-clockwise turn).  max_theta is each lens's half field of view (rad);
    # lens_radius the lens circle (px along u).
    "dual_fisheye": (
        _INTRINSICS,
        {"k1": 0.0, "k2": 0.0, "k3": 0.0, "k4": 0.0, "cx_rear": None, "cy_rear": None,
         "lens_roll": 0.0, "lens_roll_rear": None, "max_theta": math.radians(95.0), "lens_radius": None},
    ),
    # Depth360 learned lens profile: B slope weights, B bin widths (sum 1),
    # range (sx, sy) (the network's are in (0, 1)) and offset (ox, oy) in (-1, 1), in
    # Depth360's normalisation x = ox + sx (u - (W-1)/2) / ((W-1)/2).  ellipse
    # [ex, ey, ax, ay]: the valid-pixel ellipse in those normalised coordinates
    # (default [ox, oy, sx, sy]: the ellipse inscribed in the image).
    "learned": ((), {"slopes": None, "widths": None, "sx": None, "sy": None, "ox": 0.0, "oy": 0.0,
                     "ellipse": None}),
}

#: Bounds no real camera comes near; values beyond them are typos or attacks (fx = 1e-300 renders
#: all-black shards; a 200000^2 camera asks the render for 160 GB).
MAX_CAMERA_SIDE = 16384
MAX_CAMERA_PIXELS = 1 << 26  # also the largest image ingest decodes (stages/ingest_common)
FOCAL_RANGE_PX = (1e-3, 1e6)


def _side(x) -> str | None:
    return None if 0 < x <= MAX_CAMERA_SIDE else f"an integer in 1..{MAX_CAMERA_SIDE} (px)"


def _focal(x) -> str | None:
    lo, hi = FOCAL_RANGE_PX
    return None if lo <= x <= hi else f"a positive focal length in [{lo:g}, {hi:g}] px"


_CAMERA_PARAM_CHECKS: dict[str, Callable[[Any], str | None]] = {
    "fx": _focal,
    "fy": _focal,
    "max_theta": _positive,
    "lens_radius": _positive,
    # A cropped or resized learned camera may have a range outside the network's (0, 1).
    "sx": _positive,
    "sy": _positive,
    "ellipse": lambda e: None if e[2] > 0 and e[3] > 0 else f"positive ellipse semi-axes, got {e!r}",
}


def camera_schema(model: str) -> dict[str, Field]:
    required, optional = CAMERA_MODEL_PARAMS[model]
    schema = {
        "model": Field("choice", required=True, choices=tuple(CAMERA_MODEL_PARAMS)),
        "name": Field("str"),
        "width": Field("int", required=True, check=_side),
        "height": Field("int", required=True, check=_side),
        "mount": Field("mapping", default={}),
        "description": Field("str"),
    }
    for p in required:
        schema[p] = Field("float", required=True, check=_CAMERA_PARAM_CHECKS.get(p))
    for p, default in optional.items():
        kind = "list[float]" if p in ("slopes", "widths", "ellipse") else "float"
        schema[p] = Field(kind, default=default, check=_CAMERA_PARAM_CHECKS.get(p),
                          length=4 if p == "ellipse" else None)
    return schema


def validate_camera(data: Any, file=None, base: Path | None = None, prefix: str = "") -> dict:
    """Validate a camera mapping; returns a plain dict for ``Camera.from_manifest``.

    The result has every model parameter filled in and ``mount`` normalised to
    ``{"xyz": [3 floats], "rpy": [3 floats]}``.
    """
    base = base or Path(".")
    if not isinstance(data, dict):
        raise ManifestError(file, prefix.rstrip(".") or None, _type_error("a camera mapping", data))
    model = data.get("model")
    if model is None:
        raise ManifestError(file, prefix + "model", "missing required key (one of "
                            + ", ".join(CAMERA_MODEL_PARAMS) + ")")
    if model not in CAMERA_MODEL_PARAMS:
        raise ManifestError(file, prefix + "model",
                            f"expected a camera model, one of {', '.join(CAMERA_MODEL_PARAMS)}; got {model!r}")
    out = validate(data, camera_schema(model), file, base, prefix)
    out["mount"] = validate(out["mount"] or {}, MOUNT_SCHEMA, file, base, prefix + "mount.")
    if out["width"] * out["height"] > MAX_CAMERA_PIXELS:
        raise ManifestError(file, prefix + "width", f"a camera of at most {MAX_CAMERA_PIXELS} pixels, got "
                            f"{out['width']}x{out['height']}")
    for p, side in (("cx", "width"), ("cy", "height"), ("cx_rear", "width"), ("cy_rear", "height")):
        # a principal point may lie outside a cropped image, but not a hundred images away
        if out.get(p) is not None and abs(out[p]) > 100 * out[side]:
            raise ManifestError(file, prefix + p, f"a principal point within 100 image {side}s of the image, "
                                f"got {out[p]!r}")
    if model == "learned":
        for p in ("slopes", "widths", "sx", "sy"):
            if out[p] is None:
                raise ManifestError(file, prefix + p, "missing required key for the learned camera")
        if len(out["slopes"]) != len(out["widths"]) or not out["slopes"]:
            raise ManifestError(file, prefix + "widths", "expected as many bin widths as slopes (>= 1)")
        if any(w <= 0 for w in out["widths"]) or abs(sum(out["widths"]) - 1.0) > 1e-4:
            raise ManifestError(file, prefix + "widths", "expected positive bin widths that sum to 1")
        if any(s < 0 for s in out["slopes"]):
            raise ManifestError(file, prefix + "slopes", "expected non-negative slope weights")
    if model in ("ucm", "eucm", "double_sphere") and not (0.0 <= out["alpha"] <= 1.0):
        raise ManifestError(file, prefix + "alpha", f"expected a value in [0, 1], got {out['alpha']!r}")
    if model == "eucm" and out["beta"] <= 0:
        raise ManifestError(file, prefix + "beta", f"expected a positive number, got {out['beta']!r}")
    if model == "equirectangular":
        defaults = {"fx": out["width"] / (2 * math.pi), "fy": out["height"] / math.pi,
                    "cx": out["width"] / 2.0 - 0.5, "cy": out["height"] / 2.0 - 0.5}
        for p, v in defaults.items():
            if out[p] is None:
                out[p] = v
        for p in ("fx", "fy"):
            if out[p] <= 0:
                raise ManifestError(file, prefix + p, f"expected a positive number, got {out[p]!r}")
    if model == "dual_fisheye":
        if out["cx_rear"] is None:
            out["cx_rear"] = out["cx"] + out["width"] / 2.0
        if out["cy_rear"] is None:
            out["cy_rear"] = out["cy"]
    if out.get("name") is None:
        out["name"] = Path(str(file)).stem if file is not None else model
    check_name(out["name"], file, prefix + "name")
    return out


def load_camera(path: str | Path) -> dict:
    path = Path(path)
    return validate_camera(read_yaml(path), path, path.parent)


# ----------------------------------------------------------------------------
# Robots

ROBOT_SCHEMA = {
    "name": Field("str"),
    "radius": Field("float", required=True, check=_non_negative),
    "v_max": Field("float", required=True, check=_positive),
    "w_max": Field("float", required=True, check=_positive),
    "description": Field("str"),
}


def validate_robot(data, file=None, base: Path | None = None, prefix: str = "") -> dict:
    out = validate(data, ROBOT_SCHEMA, file, base or Path("."), prefix)
    if out["name"] is None:
        out["name"] = Path(str(file)).stem if file is not None else "robot"
    return out


def load_robot(path: str | Path) -> dict:
    path = Path(path)
    return validate_robot(read_yaml(path), path, path.parent)


# ----------------------------------------------------------------------------
# Datasets

DATASET_FORMATS = ("kitti", "recon", "gs", "gnm")
#: The lenses GS ingest keeps of a raw Theta S frame: both (side by side, a dual-fisheye working
#: camera; the default), the front one (as the paper) or the rear one.
GS_LENSES = ("both", "front", "rear")
DEFAULT_GS_LENS = "both"

SYNTH_SCHEMA = {
    "seed": Field("int", default=0),
    "episodes": Field("int", default=2, check=_positive),
    "frames": Field("int", default=40, check=_positive),
    # obstacles per 10 m of route placed beside it (exaug.synth.generators.world_params): clutter near
    # the paths of evaluation worlds; 0 = none (the worlds, and their bytes, of a manifest without it)
    "clutter": Field("float", default=0.0, check=lambda x: None if x >= 0 else "a number >= 0"),
}

DATASET_SCHEMA = {
    "name": Field("str"),
    "format": Field("choice", required=True, choices=DATASET_FORMATS),
    "source": Field("path", required=True),
    "rate": Field("float", check=_positive),
    "robot": Field("any", required=True),
    "camera": Field("any", required=True),
    "synth": Field("mapping"),
    "description": Field("str"),
    # kitti: which sequences (default: every sequence with a pose file)
    "sequences": Field("list[str]"),
    # gnm / gs: which split's traj_names.txt to honour, and where splits live
    "split": Field("choice", default="all", choices=("all", "train", "test")),
    "split_dir": Field("path"),
    # gs: raw dual-fisheye frames or already-cropped front fisheye; which lens of a raw frame
    # (both: the two upright lens crops side by side, a dual-fisheye working camera)
    "image_kind": Field("choice", default="auto", choices=("auto", "raw_dual", "cropped")),
    "lens": Field("choice", default=DEFAULT_GS_LENS, choices=GS_LENSES),
    # pairing window for the trainer (frames); GS/RECON 12, KITTI 2 in the paper
    "pair_window": Field("int", check=_positive),
    # a sha256sum list of source files that ingest verifies (stages/source_checksums.py)
    "checksums": Field("path"),
}


@dataclass
class DatasetManifest:
    name: str
    format: str
    source: Path
    rate: float | None
    robot: dict
    camera: dict
    file: Path | None
    synth: dict | None = None
    options: dict = field(default_factory=dict)
    camera_file: Path | None = None
    robot_file: Path | None = None


def _sub_manifest(value, key, file, base, validator):
    """A sub-manifest given as a path (relative to the manifest) or inline."""
    if isinstance(value, str):
        p = (base / value).resolve() if not Path(value).is_absolute() else Path(value)
        if not p.is_file():
            raise ManifestError(file, key, f"expected an existing manifest file, {value!r} does not exist")
        return validator(read_yaml(p), p, p.parent), p
    if isinstance(value, dict):
        return validator(value, file, base, key + "."), None
    raise ManifestError(file, key, _type_error("a manifest path or an inline mapping", value))


def load_dataset(path: str | Path) -> DatasetManifest:
    path = Path(path).resolve()
    base = path.parent
    raw = read_yaml(path)
    if isinstance(raw, dict) and raw.get("synth") is not None:
        # A generated dataset: its source need not exist before the run.
        schema = dict(DATASET_SCHEMA, source=Field("path", required=True, must_exist=False))
    else:
        schema = DATASET_SCHEMA
    d = validate(raw, schema, path, base)
    robot, robot_file = _sub_manifest(d["robot"], "robot", path, base, validate_robot)
    camera, camera_file = _sub_manifest(d["camera"], "camera", path, base, validate_camera)
    synth = validate(d["synth"], SYNTH_SCHEMA, path, base, "synth.") if d["synth"] is not None else None
    if synth is not None and not synth["clutter"]:
        del synth["clutter"]  # no clutter: the synth config of a manifest written before the knob
    if d["format"] in ("recon", "gnm") and d["rate"] is None:
        raise ManifestError(path, "rate", f"missing required key for format {d['format']}: the frame rate (Hz) "
                            "is not stored in the files")
    options = {k: d[k] for k in ("sequences", "split", "split_dir", "image_kind", "lens", "pair_window")}
    if d["checksums"] is not None:
        options["checksums"] = d["checksums"]
    return DatasetManifest(
        name=check_name(d["name"] or path.stem, path, "name"), format=d["format"], source=d["source"], rate=d["rate"],
        robot=robot, camera=camera, file=path, synth=synth, options=options,
        camera_file=camera_file, robot_file=robot_file,
    )


# ----------------------------------------------------------------------------
# Runs

DEPTH_SCHEMA = {
    "estimator": Field("choice", default="gt", choices=("gt", "selfsup", "exaug-official")),
    "checkpoint": Field("path"),
    "scale": Field("float", check=_positive),
}

RUN_SCHEMA = {
    "name": Field("str"),
    "out": Field("path", required=True, must_exist=False),
    "datasets": Field("list[str]", required=True),
    "target_cameras": Field("list[str]", default=[]),
    "depth": Field("mapping", default={}),
    "params": Field("mapping", default={}),
    "experiments": Field("mapping"),
    "description": Field("str"),
    # the lens(es) every GS dataset of the run keeps of its raw frames (default: each dataset
    # manifest's own): the setting of a front-lens against both-lenses comparison
    "lens": Field("choice", choices=GS_LENSES),
}

#: Stage names whose params a run manifest may set.
RUN_PARAM_STAGES = ("synth", "ingest", "depth", "clouds", "render", "train", "evaluate", "export")


@dataclass
class RunManifest:
    name: str
    out: Path
    datasets: list[DatasetManifest]
    target_cameras: list[dict]
    target_camera_files: list[Path]
    depth: dict
    params: dict
    file: Path
    experiments: dict | None = None
    lens: str | None = None  # GS datasets' lens for this run (None: each dataset manifest's)


def load_run(path: str | Path, extra_cameras: list[str | Path] = ()) -> RunManifest:
    path = Path(path).resolve()
    base = path.parent
    d = validate(read_yaml(path), RUN_SCHEMA, path, base)
    if not d["datasets"]:
        raise ManifestError(path, "datasets", "expected at least one dataset manifest")
    datasets = []
    for i, rel in enumerate(d["datasets"]):
        p = (base / rel).resolve()
        if not p.is_file():
            raise ManifestError(path, f"datasets[{i}]", f"expected an existing dataset manifest, {rel!r} does not exist")
        datasets.append(load_dataset(p))
    names = [ds.name for ds in datasets]
    if len(set(names)) != len(names):
        raise ManifestError(path, "datasets", f"expected distinct dataset names, got {names}")
    cams, cam_files = [], []
    for i, rel in enumerate(list(d["target_cameras"]) + [str(Path(c).resolve()) for c in extra_cameras]):
        p = (base / rel).resolve()
        if not p.is_file():
            raise ManifestError(path, f"target_cameras[{i}]", f"expected an existing camera manifest, {rel!r} does not exist")
        if p in cam_files:
            continue
        cam = load_camera(p)
        clash = next((f for c, f in zip(cams, cam_files) if c["name"] == cam["name"]), None)
        if clash is not None:  # shards are named by camera: the second would replace the first's
            raise ManifestError(path, f"target_cameras[{i}]", f"expected distinct camera names; {p} and {clash} "
                                f"are both named {cam['name']!r}")
        cams.append(cam)
        cam_files.append(p)
    depth = validate(d["depth"], DEPTH_SCHEMA, path, base, "depth.")
    params = d["params"] or {}
    for k, v in params.items():
        if k not in RUN_PARAM_STAGES:
            raise ManifestError(path, f"params.{k}", f"unknown stage; expected one of {', '.join(RUN_PARAM_STAGES)}")
        if not isinstance(v, dict):
            raise ManifestError(path, f"params.{k}", _type_error("a mapping of stage params", v))
    # the experiments section stays the raw mapping: the experiments layer validates it
    # (exaug.experiments.schemas.load_run_manifest, which every command reads a run manifest with)
    return RunManifest(
        name=d["name"] or path.stem, out=d["out"], datasets=datasets, target_cameras=cams,
        target_camera_files=cam_files, depth=depth, params=params, file=path, experiments=d["experiments"],
        lens=d["lens"],
    )
