"""Packaging (issue 13, item 9): the wheel carries the DBC and the data files, and a
fresh virtual environment with the wheel installed (not editable) runs `ehs-hil simulate`
and `ehs-hil demo` to the end.

The build-and-install test is opt in (`pytest -m wheel`, a step of its own in .ci/run):
it builds a wheel (pip, build isolation: setuptools from the index), which takes a
minute. The layout checks run in the default suite.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]


def _package_folders() -> set[str]:
    """Every folder of ehs_hil/ and sim_target/ that holds Python modules, as a dotted name."""
    found = set()
    for top in ("ehs_hil", "sim_target"):
        for d in [ROOT / top, *(p for p in (ROOT / top).rglob("*") if p.is_dir())]:
            if "__pycache__" in d.parts:
                continue
            if any(d.glob("*.py")):
                found.add(".".join(d.relative_to(ROOT).parts))
    return found


def test_every_package_folder_is_packaged():
    listed = set(SETUPTOOLS["packages"])
    missing = _package_folders() - listed
    assert not missing, f"add {sorted(missing)} to [tool.setuptools] packages in pyproject.toml"


def test_package_data_names_only_folders_and_files_that_exist():
    mapping = SETUPTOOLS.get("package-dir", {})
    for package, folder in mapping.items():
        assert (ROOT / folder).is_dir(), f"package-dir {package} = {folder}: no such folder"
        assert package in SETUPTOOLS["packages"]
    data = SETUPTOOLS["package-data"]
    for package, patterns in data.items():
        folder = ROOT / mapping.get(package, package.replace(".", "/"))
        assert folder.is_dir(), f"package-data {package}: {folder} does not exist"
        assert any(any(folder.glob(p)) for p in patterns), f"package-data {package}: no file matches {patterns}"
    # the DBC the code loads by default is the repo's one source file, shipped as ehs_hil.data
    assert "*.dbc" in data["ehs_hil.data"] and mapping["ehs_hil.data"] == "dbc"
    assert (ROOT / "dbc" / "ehs_hil.dbc").is_file()
    assert not (ROOT / "ehs_hil" / "data").exists(), "keep one copy of the data files: dbc/ and params/ in the repo"


def _clean_env() -> dict:
    """No PYTHONPATH (the tests put the source tree there) and no user site."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env["PYTHONNOUSERSITE"] = "1"
    return env


def _run(argv, cwd, timeout=600, env=None):
    proc = subprocess.run([str(a) for a in argv], cwd=cwd, env=env or _clean_env(), capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(map(str, argv))} -> {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.mark.wheel
def test_the_wheel_installed_in_a_fresh_venv_runs_simulate_and_demo(tmp_path):
    # build from a copy, so the source tree gets no build/ or egg-info
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "out", "build", "dist", "*.egg-info",
                                                             "__pycache__", ".pytest_cache", ".venv*"))
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--disable-pip-version-check", "-q", "-w", dist,
          str(src.resolve())], cwd=tmp_path, timeout=900)
    wheels = list(dist.glob("ehs_hil-*.whl"))
    assert len(wheels) == 1, list(dist.iterdir())
    import zipfile

    names = zipfile.ZipFile(wheels[0]).namelist()
    assert "ehs_hil/data/ehs_hil.dbc" in names and "ehs_hil/data/params/realistic-sensors.toml" in names

    # a fresh venv; the dependencies come from this interpreter's site-packages when they
    # are there (no network needed), else from the index
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True, system_site_packages=True, clear=True).create(env_dir)
    py = env_dir / "bin" / "python"
    have_deps = subprocess.run([py, "-c", "import can, cantools, numpy, msgpack"], cwd=tmp_path, env=_clean_env(),
                               capture_output=True).returncode == 0
    _run([py, "-m", "pip", "install", "--disable-pip-version-check", "-q", "--ignore-installed",
          *(["--no-deps"] if have_deps else []), wheels[0]], cwd=tmp_path, timeout=900)
    probe = _run([py, "-c", "import json, ehs_hil, ehs_hil.protocol as p; "
                  "print(json.dumps({'file': ehs_hil.__file__, 'dbc': str(p.DEFAULT_DBC_PATH)}))"], cwd=tmp_path)
    where = json.loads(probe.stdout)
    site = Path(subprocess.run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, env=_clean_env()).stdout.strip())
    assert Path(where["file"]).resolve().is_relative_to(site.resolve()), where  # the wheel's, not an editable one
    assert Path(where["dbc"]).resolve() == (site / "ehs_hil" / "data" / "ehs_hil.dbc").resolve(), where
    assert not Path(where["file"]).resolve().is_relative_to(ROOT.resolve())

    exe = env_dir / "bin" / "ehs-hil"
    sim = _run([exe, "simulate", "--scenario", "step", "--json", tmp_path / "step.json"], cwd=tmp_path)
    assert "overshoot_pct" in sim.stdout
    demo = _run([exe, "demo", "--out", tmp_path / "demo"], cwd=tmp_path, timeout=900)
    assert "wrote" in demo.stdout and "FAILED" not in demo.stdout, demo.stdout
    assert (tmp_path / "demo" / "report.md").is_file()
    assert len(list((tmp_path / "demo").glob("*_*.json"))) >= 6
