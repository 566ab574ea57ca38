"""Hostile files run no code: a traj_data.pkl or a checkpoint that would run code when unpickled is
refused by name, and the file its payload would create never appears.  Real files still load."""

from __future__ import annotations

import io
import os
import pickle
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from click.testing import CliRunner
from fixtures_formats import write_gnm_traj

from exaug.pipeline.errors import InputError, StageError
from exaug.pipeline.manifests import validate_camera
from exaug.stages.ingest_gnm import load_traj_data

REPO = Path(__file__).resolve().parents[1]
N = 6


class _Runstring:
    """Unpickles to numpy.testing's runstring(code, {}): exec of arbitrary Python (allowed today:
    every numpy.* global was let through)."""

    def __init__(self, target: Path):
        self.code = f"open({str(target)!r}, 'w').write('pwned')"

    def __reduce__(self):
        from numpy.testing._private.utils import runstring

        return runstring, (self.code, {})


class _System:
    def __init__(self, target: Path):
        self.cmd = f"touch {target}"

    def __reduce__(self):
        return os.system, (self.cmd,)


class _Open:
    """Unpickles to builtins.open(target, 'w'): creates the file."""

    def __init__(self, target: Path):
        self.target = str(target)

    def __reduce__(self):
        return open, (self.target, "w")


PAYLOADS = {"numpy-runstring": (_Runstring, "numpy.testing._private.utils.runstring"),
            "os-system": (_System, "system")}


def _cli_ingest(tmp_path: Path, src: Path, *extra: str):
    from exaug.cli import main

    cam_file = tmp_path / "cam.yaml"
    cam_file.write_text(yaml.safe_dump(validate_camera({"model": "kannala_brandt", "width": 64, "height": 48,
                                                        "fx": 25.6, "fy": 25.6, "cx": 32, "cy": 24})))
    robot_file = tmp_path / "robot.yaml"
    robot_file.write_text(yaml.safe_dump({"radius": 0.25, "v_max": 2.0, "w_max": 1.5}))
    args = ["ingest", "--format", "gnm", "--src", str(src), "--out", str(tmp_path / "out.zarr"), "--camera",
            str(cam_file), "--robot", str(robot_file), "--rate", "4", "--min-episode-frames", "2", *extra]
    return CliRunner().invoke(main, args)


@pytest.mark.parametrize("payload", list(PAYLOADS))
def test_hostile_traj_data_runs_no_code_and_is_refused_by_name(payload, tmp_path):
    src = tmp_path / "src"
    write_gnm_traj(src, "good", frames=N)
    t = write_gnm_traj(src, "evil", frames=N)
    target = tmp_path / "pwned"
    cls, global_name = PAYLOADS[payload]
    pkl = t["dir"] / "traj_data.pkl"
    pkl.write_bytes(pickle.dumps({"position": cls(target), "yaw": np.zeros(N)}))

    r = _cli_ingest(tmp_path, src)
    assert not target.exists(), "unpickling traj_data.pkl ran the payload"
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    assert str(pkl) in r.output and global_name in r.output and "refused" in r.output
    assert not (tmp_path / "out.zarr").exists()

    r = _cli_ingest(tmp_path, src, "--on-error", "skip")
    assert not target.exists()
    assert r.exit_code == 0, r.output
    assert "evil" in r.output and global_name in r.output  # listed as a skipped source, with the reason


def _numpy1_pickle(obj, protocol: int) -> bytes:
    """The bytes numpy 1.x writes: its reconstructors live in numpy.core.* (numpy 2: numpy._core.*)."""
    from numpy._core import multiarray, numeric

    rename = {id(multiarray._reconstruct): "numpy.core.multiarray", id(multiarray.scalar): "numpy.core.multiarray",
              id(numeric._frombuffer): "numpy.core.numeric"}

    class P(pickle._Pickler):
        def save_global(self, o, name=None):
            mod = rename.get(id(o))
            if mod is None:
                return super().save_global(o, name)
            if self.proto >= 4:
                self.save(mod)
                self.save(o.__name__)
                self.write(pickle.STACK_GLOBAL)
            else:
                self.write(pickle.GLOBAL + f"{mod}\n{o.__name__}\n".encode())
            self.memoize(o)

    # The pure-Python pickler dispatches Python functions (_frombuffer) through its class table.
    P.dispatch = dict(pickle._Pickler.dispatch)
    P.dispatch[types.FunctionType] = P.save_global

    buf = io.BytesIO()
    P(buf, protocol=protocol).dump(obj)
    data = buf.getvalue()
    assert b"numpy.core." in data and b"numpy._core" not in data
    return data


@pytest.mark.parametrize("numpy_major", [1, 2])
@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_real_traj_data_of_numpy_1_and_2_loads(numpy_major, protocol, tmp_path):
    rng = np.random.default_rng(protocol)
    data = {"position": rng.normal(size=(7, 2)), "yaw": rng.normal(size=(7, 1)).astype(np.float32),
            "meta": {"rate": np.float64(4.0), "n": np.int64(7), "tags": ["a", (1, 2)]}}
    raw = _numpy1_pickle(data, protocol) if numpy_major == 1 else pickle.dumps(data, protocol=protocol)
    p = tmp_path / "traj_data.pkl"
    p.write_bytes(raw)
    got = load_traj_data(p, 7)
    np.testing.assert_array_equal(got["position"], data["position"])
    np.testing.assert_array_equal(got["yaw"], data["yaw"])
    assert got["yaw"].dtype == np.float32 and got["meta"]["n"] == 7 and got["meta"]["tags"] == ["a", (1, 2)]


def test_a_pickle_naming_an_unlisted_numpy_function_is_refused(tmp_path):
    """Only the array/scalar reconstructors are allowed, not numpy as a whole (np.save writes files)."""
    p = tmp_path / "traj_data.pkl"

    class Save:
        def __reduce__(self):
            return np.save, (str(tmp_path / "written.npy"), np.zeros(1))

    p.write_bytes(pickle.dumps({"position": Save(), "yaw": np.zeros(1)}))
    with pytest.raises(InputError) as ei:
        load_traj_data(p, 1)
    assert not (tmp_path / "written.npy").exists()
    assert "numpy.save" in str(ei.value) and str(p) in str(ei.value)


# ----------------------------------------------------------------------------
# Checkpoints


def _hostile_checkpoint(path: Path, target: Path) -> None:
    torch.save({"format": "exaug.depth-checkpoint/1", "model": {"w": torch.zeros(2)}, "x": _Open(target)}, path)


def test_hostile_depth_checkpoint_runs_no_code(tmp_path):
    from exaug.depthnet.train import load_checkpoint

    ck, target = tmp_path / "evil.pt", tmp_path / "pwned"
    _hostile_checkpoint(ck, target)
    with pytest.raises(StageError) as ei:
        load_checkpoint(ck)
    msg = str(ei.value)
    assert not target.exists()
    assert str(ck) in msg and "refusing" in msg and "open" in msg and "\n" not in msg


def test_hostile_policy_checkpoint_runs_no_code(tmp_path):
    from exaug.trainer.loading import load_policy

    target = tmp_path / "pwned"
    _hostile_checkpoint(tmp_path / "model.pt", target)
    with pytest.raises(StageError) as ei:
        load_policy(tmp_path)
    assert not target.exists()
    assert str(tmp_path / "model.pt") in str(ei.value) and "\n" not in str(ei.value)


def test_hostile_official_weights_run_no_code(tmp_path):
    from exaug.depthnet.official import WeightsError, _read

    target = tmp_path / "pwned"
    _hostile_checkpoint(tmp_path / "encoder.pth", target)
    with pytest.raises(WeightsError) as ei:
        _read(tmp_path / "encoder.pth")
    assert not target.exists() and str(tmp_path / "encoder.pth") in str(ei.value)


def test_a_damaged_checkpoint_is_one_line_naming_the_file(tmp_path):
    from exaug.depthnet.train import load_checkpoint

    ck = tmp_path / "garbage.pt"
    ck.write_bytes(b"not a checkpoint" * 8)
    with pytest.raises(StageError) as ei:
        load_checkpoint(ck)
    assert str(ck) in str(ei.value) and "\n" not in str(ei.value)


def test_the_shipped_depth_model_loads_weights_only():
    from exaug.depthnet.train import load_checkpoint

    state = load_checkpoint(REPO / "models" / "depth_demo.pt")
    assert state["format"] == "exaug.depth-checkpoint/1" and state["encoder"] and state["decoder"]
