"""The installed package: every folder of the tree is in the wheel, and a plain install works alone.

The repository root shows the architecture (pipeline/, stages/, trainer/, ...); pyproject.toml maps
each folder to exaug.<name>.  These tests catch a new subpackage or data file left out of the
wheel, and code that reaches into the checkout (a non-editable install has none).
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import tomllib

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
PACKAGE_DIR = PYPROJECT["tool"]["setuptools"]["package-dir"]
PACKAGES = PYPROJECT["tool"]["setuptools"]["packages"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # Built from a copy of what the wheel is made of, so the checkout gets no build/ folder.
    src = tmp_path_factory.mktemp("src")
    for f in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / f, src / f)
    for folder in PACKAGE_DIR.values():
        shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    res = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                          "-w", str(out), str(src)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    (whl,) = out.glob("exaug-*.whl")
    return whl


def source_packages() -> dict[str, Path]:
    """exaug.<dotted name> -> folder, for every folder with an __init__.py under a mapped root."""
    found = {}
    for name, folder in PACKAGE_DIR.items():
        root = REPO / folder
        for init in root.rglob("__init__.py"):
            if "__pycache__" in init.parts:
                continue
            rel = init.parent.relative_to(root).parts
            found[".".join((name, *rel))] = init.parent
    return found


def test_every_folder_package_at_the_root_is_mapped_and_listed():
    roots = {p.name for p in REPO.iterdir() if (p / "__init__.py").is_file() and p.name != "tests"}
    assert roots == set(PACKAGE_DIR.values()), "a folder package at the root is missing from package-dir"
    assert set(source_packages()) == set(PACKAGES), "a subpackage is missing from [tool.setuptools] packages"


def test_the_wheel_holds_every_module_and_shipped_manifest_of_the_tree(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = set()
    for dotted, folder in source_packages().items():
        prefix = dotted.replace(".", "/")
        expected |= {f"{prefix}/{f.name}" for f in folder.glob("*.py")}
    for kind in ("cameras", "robots", "datasets"):
        expected |= {f"exaug/manifests/{p.relative_to(REPO / 'manifests')}"
                     for p in (REPO / "manifests" / kind).rglob("*.yaml")}
    expected.add("exaug/pipeline/splat_kernel.c")  # the render kernel's source, compiled where it is installed
    assert expected, "nothing expected: the mapping was not read"
    assert sorted(expected - names) == []
    assert not any(n.startswith(("pipeline/", "stages/", "trainer/", "tests/")) for n in names), \
        "a folder was installed as a top-level module"


def test_a_plain_install_outside_the_checkout_synthesises_and_ingests(wheel, tmp_path):
    """A fresh venv holding the wheel (not an editable install) runs `exaug synth` and `exaug ingest`
    with the default cameras and robots, from a folder outside the checkout."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # The dependencies (torch, open3d, ...) come from the project's venv, whose own .pth files,
    # the editable install's among them, are not processed from a path line.
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    res = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q",
                          str(wheel)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    where = subprocess.run([str(py), "-c", "import exaug.pipeline.manifests as m; print(m.__file__)"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, check=True).stdout
    assert str(site) in where, f"exaug imported from {where}, not from the installed wheel"
    exaug = venv / "bin" / "exaug"
    res = subprocess.run([str(exaug), "synth", "--dataset", "gs", "--out", "raw/gs", "--episodes", "1",
                          "--frames", "10"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-1500:] + res.stderr[-1500:]
    res = subprocess.run([str(exaug), "ingest", "--format", "gs", "--src", "raw/gs", "--out", "gs.zarr",
                          "--min-episode-frames", "4"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stdout[-1500:] + res.stderr[-1500:]
    assert (tmp_path / "gs.zarr" / "_stage.json").is_file()
