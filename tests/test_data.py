"""pplkit.data: the shipped recipes and oracles are found through the installed package.

The slow test installs pplkit (not editable) into a fresh virtualenv outside the checkout,
with no download (the dependencies come from this environment), and runs
``pplkit build --list`` and the demo recipe there.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from pplkit.build.recipe import list_recipes, load_recipe, resolve_recipe_path
from pplkit.cli.app import app
from pplkit.data import DATA_ENV, data_dir, oracles_dir, recipes_dir
from pplkit.errors import PplkitError
from tests.fixtures_recipe import recipe_text

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


def test_the_data_folder_is_the_package_data():
    folder = data_dir()
    assert (folder / "__init__.py").is_file() and folder.name == "datasets"  # the package pplkit.datasets
    assert (recipes_dir() / "demo.toml").is_file()
    assert (oracles_dir() / "button-press-v3" / "zoo.json").is_file()
    assert resolve_recipe_path("demo") == recipes_dir() / "demo.toml"
    assert load_recipe("demo").zoo_path == (oracles_dir() / "button-press-v3").resolve()


def test_pplkit_data_names_another_folder(tmp_path, monkeypatch):
    (tmp_path / "recipes").mkdir()
    (tmp_path / "recipes" / "mine.toml").write_text(recipe_text("mine", zoo=tmp_path / "zoo"))
    monkeypatch.setenv(DATA_ENV, str(tmp_path))
    assert data_dir() == tmp_path.resolve() and recipes_dir() == tmp_path.resolve() / "recipes"
    assert [name for name, _, _ in list_recipes()] == ["mine"]
    assert resolve_recipe_path("mine") == tmp_path.resolve() / "recipes" / "mine.toml"
    with pytest.raises(PplkitError, match="no recipe 'demo'"):
        resolve_recipe_path("demo")  # the shipped ones are not looked at then
    result = runner.invoke(app, ["build", "--list"], env={"COLUMNS": "300", DATA_ENV: str(tmp_path)})
    assert result.exit_code == 0, result.output
    assert "mine" in result.output and f"in {tmp_path.resolve() / 'recipes'} ($PPLKIT_DATA" in result.output


def test_a_missing_data_folder_is_one_error_line(tmp_path, monkeypatch):
    missing = tmp_path / "nowhere"
    monkeypatch.setenv(DATA_ENV, str(missing))
    with pytest.raises(PplkitError, match="not a folder"):
        data_dir()
    result = runner.invoke(app, ["build", "--list"], env={DATA_ENV: str(missing)})
    assert result.exit_code == 2
    assert result.output.strip().splitlines()[0].startswith("error: $PPLKIT_DATA names")
    assert "Traceback" not in result.output


def _copy_source(dest: Path) -> Path:
    """The files a clone would have (tracked, plus new files git does not ignore)."""
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True,
                            check=True).stdout.decode().split("\0")
    for name in filter(None, listed):
        src = ROOT / name
        if src.is_file():
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    return dest


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs the git checkout")
def test_a_non_editable_install_outside_the_checkout_builds_the_demo(tmp_path):
    src = _copy_source(tmp_path / "src")
    wheels = tmp_path / "wheels"
    env = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1", "OMP_NUM_THREADS": "1"}
    env.pop(DATA_ENV, None)
    # Build the wheel with this environment's setuptools; install it, without dependencies, into a
    # fresh venv that sees this environment's packages through a .pth line (no download).
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                    str(src)], check=True, env=env, cwd=tmp_path)
    (wheel,) = wheels.glob("pplkit-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=env)
    python = venv / "bin" / "python"
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "_pplkit_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True, env=env)
    shutil.rmtree(src)  # nothing of the source tree is left to find

    work = tmp_path / "elsewhere"
    work.mkdir()
    where = subprocess.run([str(python), "-c", "import pplkit, pplkit.data; print(pplkit.__file__); print(pplkit.data.data_dir())"],
                           capture_output=True, text=True, check=True, env=env, cwd=work).stdout.split()
    assert all(p.startswith(site) for p in where), where
    pplkit = str(venv / "bin" / "pplkit")
    listing = subprocess.run([pplkit, "build", "--list"], capture_output=True, text=True, env={**env, "COLUMNS": "300"},
                             cwd=work)
    assert listing.returncode == 0, listing.stderr
    assert "demo" in listing.stdout and "button-press-heterogeneous-sparse" in listing.stdout

    built = subprocess.run([pplkit, "build", "demo", "--out", "demo"], capture_output=True, text=True, env=env, cwd=work)
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-2000:]
    with h5py.File(work / "demo" / "dataset.h5", "r") as f:
        assert f.attrs["kind"] == "dataset" and len(f["pairs/label"]) == 3000
    checked = subprocess.run([pplkit, "validate", "demo/dataset.h5"], capture_output=True, text=True, env=env, cwd=work)
    assert checked.returncode == 0, checked.stdout + checked.stderr


def test_setup_cfg_installs_every_package_of_the_source():
    import configparser

    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    listed = set(cfg["options"]["packages"].split())
    found = {"pplkit", "pplkit.cli", "pplkit.datasets"} | {f"pplkit.{p.parent.name}" for p in (ROOT / "pplkit").glob("*/__init__.py")}
    assert found - listed == set()  # a package missing here is missing from a non-editable install
