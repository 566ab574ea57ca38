"""A simulated robot: a robot manifest (radius, v_max, w_max) + a camera manifest at its mount,
plus the height band its body occupies above the ground.

Robot manifests (pipeline/manifests.py) have no body height yet; ``body_z`` defaults to the
project's one body height band (pipeline/schemas.py DEFAULT_HEIGHT_BAND, 0.2-0.65 m above the
local ground), the band the J_geo clouds and the offline evaluation use, so the closed loop
calls a collision what training penalised.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from exaug.pipeline.manifests import ManifestError, load_camera, read_yaml, validate_camera, validate_robot
from exaug.pipeline.schemas import DEFAULT_HEIGHT_BAND

DEFAULT_BODY_Z = DEFAULT_HEIGHT_BAND


@dataclass
class SimRobot:
    """radius [m], v_max [m/s], w_max [rad/s], body_z (z_min, z_max) [m above the ground],
    camera: a validated camera manifest dict (with its mount, robot frame)."""

    name: str
    radius: float
    v_max: float
    w_max: float
    camera: dict
    body_z: tuple = DEFAULT_BODY_Z
    description: str | None = None
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_manifests(cls, robot, camera, body_z=None) -> "SimRobot":
        """``robot``, ``camera``: manifest paths or mappings.  A robot mapping may carry
        ``body_z: [z_min, z_max]`` (read here, before the robot schema sees the rest)."""
        if isinstance(robot, (str, Path)):
            raw = read_yaml(robot)
            file = Path(robot)
        else:
            raw, file = dict(robot), None
        raw = dict(raw) if isinstance(raw, dict) else raw
        bz = raw.pop("body_z", None) if isinstance(raw, dict) else None
        r = validate_robot(raw, file, file.parent if file is not None else None)
        cam = load_camera(camera) if isinstance(camera, (str, Path)) else validate_camera(dict(camera))
        bz = body_z if body_z is not None else (bz if bz is not None else DEFAULT_BODY_Z)
        if not (isinstance(bz, (list, tuple)) and len(bz) == 2 and 0 <= float(bz[0]) < float(bz[1])):
            raise ManifestError(file, "body_z", f"expected [z_min, z_max] with 0 <= z_min < z_max, got {bz!r}")
        if cam.get("name") is None:
            cam["name"] = Path(str(camera)).stem if isinstance(camera, (str, Path)) else cam["model"]
        return cls(name=r["name"], radius=float(r["radius"]), v_max=float(r["v_max"]), w_max=float(r["w_max"]),
                   camera=cam, body_z=(float(bz[0]), float(bz[1])), description=r.get("description"))

    def camera_object(self, size=None):
        """The :class:`exaug.pipeline.cameras.Camera`, resized to ``size`` (w, h) px if given."""
        from exaug.pipeline.cameras import Camera  # lazy: loads torch

        cam = Camera.from_manifest(self.camera)
        if size is not None and (cam.width, cam.height) != (int(size[0]), int(size[1])):
            cam = cam.resize(int(size[0]), int(size[1]))
        return cam

    def to_json(self) -> dict:
        return {"name": self.name, "radius": self.radius, "v_max": self.v_max, "w_max": self.w_max,
                "body_z": list(self.body_z), "camera": self.camera}

    @classmethod
    def from_json(cls, d: dict) -> "SimRobot":
        return cls(name=d["name"], radius=float(d["radius"]), v_max=float(d["v_max"]), w_max=float(d["w_max"]),
                   camera=d["camera"], body_z=tuple(d.get("body_z", DEFAULT_BODY_Z)))
