"""Bad manifests give one clear message naming the file, the key and what was expected (exit 2)."""

import textwrap
from pathlib import Path

import pytest
from click.testing import CliRunner

from exaug.cli import main
from exaug.experiments.schemas import load_run_manifest
from exaug.pipeline.manifests import ManifestError, load_camera, load_dataset, load_robot

CAMERA = """\
model: pinhole
width: 128
height: 128
fx: 100.0
fy: 100.0
cx: 63.5
cy: 63.5
mount: {xyz: [0.2, 0.0, 0.3], rpy: [0.0, 0.0, 0.0]}
"""
ROBOT = "radius: 0.2\nv_max: 0.5\nw_max: 1.0\n"


def write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def tree(tmp_path):
    write(tmp_path / "cameras" / "cam.yaml", CAMERA)
    write(tmp_path / "robots" / "bot.yaml", ROBOT)
    (tmp_path / "src").mkdir()
    write(tmp_path / "datasets" / "ds.yaml", """\
        format: recon
        source: ../src
        rate: 4.0
        robot: ../robots/bot.yaml
        camera: ../cameras/cam.yaml
        """)
    write(tmp_path / "runs" / "run.yaml", """\
        out: ../out
        datasets: [../datasets/ds.yaml]
        target_cameras: [../cameras/cam.yaml]
        """)
    return tmp_path


def test_valid_tree_loads_with_defaults_and_relative_paths(tree):
    run = load_run_manifest(tree / "runs" / "run.yaml")
    assert run.out == (tree / "out").resolve()
    ds = run.datasets[0]
    assert ds.name == "ds" and ds.format == "recon" and ds.rate == 4.0
    assert ds.source == (tree / "src").resolve()
    assert ds.camera["k1"] == 0.0 and ds.camera["mount"]["xyz"] == [0.2, 0.0, 0.3]
    assert run.target_cameras[0]["name"] == "cam"
    assert run.depth["estimator"] == "gt"


@pytest.mark.parametrize("kind, text, key, expected", [
    ("camera", CAMERA + "focal: 3\n", "focal", "unknown key"),
    ("camera", CAMERA.replace("width: 128", "width: wide"), "width", "expected an integer"),
    ("camera", CAMERA.replace("fx: 100.0", "fx: -100.0"), "fx", "positive"),
    ("camera", CAMERA.replace("model: pinhole", "model: fisheye9000"), "model", "expected a camera model"),
    ("camera", CAMERA.replace("fy: 100.0\n", ""), "fy", "missing required key"),
    ("camera", CAMERA.replace("xyz: [0.2, 0.0, 0.3]", "xyz: [0.2, 0.0]"), "mount.xyz", "3 values"),
    ("robot", ROBOT.replace("radius: 0.2", "radius: -1"), "radius", "non-negative"),
    ("robot", ROBOT + "wheels: 4\n", "wheels", "unknown key"),
])
def test_bad_camera_or_robot_names_file_key_and_expectation(tmp_path, kind, text, key, expected):
    path = write(tmp_path / f"{kind}.yaml", text)
    with pytest.raises(ManifestError) as err:
        (load_camera if kind == "camera" else load_robot)(path)
    msg = str(err.value)
    assert str(path) in msg and f"'{key}'" in msg and expected in msg


def test_missing_source_path_is_named(tree):
    write(tree / "datasets" / "ds.yaml", (tree / "datasets" / "ds.yaml").read_text().replace("../src", "../nope"))
    with pytest.raises(ManifestError, match=r"ds.yaml: key 'source': expected an existing path"):
        load_dataset(tree / "datasets" / "ds.yaml")


def test_missing_rate_for_recon_is_named(tree):
    p = tree / "datasets" / "ds.yaml"
    write(p, p.read_text().replace("rate: 4.0\n", ""))
    with pytest.raises(ManifestError, match="key 'rate'"):
        load_dataset(p)


def test_generated_dataset_source_need_not_exist_yet(tree):
    p = tree / "datasets" / "ds.yaml"
    write(p, p.read_text().replace("../src", "../later") + "synth: {seed: 1, episodes: 2, frames: 5}\n")
    ds = load_dataset(p)
    assert ds.synth == {"seed": 1, "episodes": 2, "frames": 5}


def test_unknown_stage_in_run_params(tree):
    p = tree / "runs" / "run.yaml"
    write(p, p.read_text() + "params: {polish: {x: 1}}\n")
    with pytest.raises(ManifestError, match="params.polish"):
        load_run_manifest(p)


def test_the_pipeline_reads_the_experiments_section_raw_and_the_experiments_layer_validates_it(tree):
    """pipeline.manifests.load_run knows nothing of the paper's tables: it keeps ``experiments`` the
    mapping it read; experiments.schemas.load_run_manifest validates it (file and key named)."""
    from exaug.pipeline.manifests import load_run

    p = tree / "runs" / "run.yaml"
    write(p, p.read_text() + "experiments: {robot: ../robots/bot.yaml, table_z: {}}\n")
    assert load_run(p).experiments == {"robot": "../robots/bot.yaml", "table_z": {}}
    with pytest.raises(ManifestError, match=r"run.yaml: key 'experiments.table_z'"):
        load_run_manifest(p)


def test_yaml_syntax_error_gives_line(tmp_path):
    p = write(tmp_path / "cam.yaml", "model: [pinhole\n")
    with pytest.raises(ManifestError, match="valid YAML at line"):
        load_camera(p)


@pytest.mark.parametrize("command", ["run", "status"])
def test_cli_exit_code_2_and_no_traceback(tree, command):
    cam = tree / "cameras" / "cam.yaml"
    write(cam, CAMERA.replace("fx: 100.0", "fx: -5"))
    result = CliRunner().invoke(main, [command, str(tree / "runs" / "run.yaml")])
    assert result.exit_code == 2
    assert "Traceback" not in result.output
    assert "cam.yaml" in result.output and "'fx'" in result.output
