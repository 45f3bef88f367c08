"""The package as pip installs it: `invrender --version`, and a wheel built from the source tree that holds every
subpackage, the package data and the command, and nothing of a working copy (caches, build metadata).
CI (.ci/run) goes further: it installs that wheel into a fresh venv and runs the quick start from it."""

import importlib.metadata
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import invrender

REPO = Path(__file__).resolve().parents[1]


def test_version_option():
    command = Path(sys.executable).with_name("invrender")
    out = subprocess.run([str(command), "--version"], capture_output=True, text=True, timeout=120, check=True).stdout
    assert out.strip() == f"invrender {invrender.__version__}"
    assert importlib.metadata.version("invrender") == invrender.__version__


@pytest.mark.skipif(not (REPO / "pyproject.toml").is_file(), reason="not a source checkout")
def test_wheel_holds_the_package_and_nothing_else(tmp_path):
    source = tmp_path / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    shutil.copytree(REPO / "src", source / "src", ignore=shutil.ignore_patterns("*.egg-info"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path / "dist"),
                    str(source)], check=True, capture_output=True, timeout=300)
    [wheel] = (tmp_path / "dist").glob("invrender-*.whl")
    assert wheel.name.startswith(f"invrender-{invrender.__version__}-")
    names = set(zipfile.ZipFile(wheel).namelist())
    packages = {p.parent.relative_to(source / "src").as_posix() for p in (source / "src").rglob("__init__.py")}
    assert {f"{p}/__init__.py" for p in packages} <= names
    assert "invrender/py.typed" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith((".pyc", ".nbi", ".nbc"))]
    info = f"invrender-{invrender.__version__}.dist-info"
    entry_points = zipfile.ZipFile(wheel).read(f"{info}/entry_points.txt").decode()
    assert "invrender = invrender.cli:main" in entry_points
    metadata = zipfile.ZipFile(wheel).read(f"{info}/METADATA").decode()
    assert "Requires-Dist: openexr" in metadata
