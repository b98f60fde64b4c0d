"""The vcan0 guest runs any interpreter, wherever it lives (issue 13, item 13).

CI systems often keep virtualenvs in temporary directories; the User-Mode Linux guest of
tools/with-vcan0 has its own tmpfs on /tmp, which hid such a virtualenv ("No such file or
directory" for its python, "No module named 'cantools'" for its packages). with-vcan0 now
asks the command's interpreter what it needs (tools/uml/python-paths) and mounts that
read-only in the guest.

The quick check runs in the default suite; the guest itself is opt in (`pytest -m guest`,
a step of .ci/run): a virtualenv under /tmp without system site-packages, the dependencies
installed into it with pip, and `tools/with-vcan0 <venv>/bin/python -m pytest -m vcan`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PATHS = ROOT / "tools" / "uml" / "python-paths"


def _paths(python: Path | str) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    out = subprocess.run([str(python), str(PATHS)], capture_output=True, text=True, env=env, timeout=60, check=True)
    return out.stdout.splitlines()


def test_python_paths_names_a_tmp_virtualenv_and_the_python_it_was_made_from():
    with tempfile.TemporaryDirectory(prefix="ehs-venv-", dir="/tmp") as tmp:
        env_dir = Path(tmp) / "venv"
        venv.EnvBuilder(with_pip=False, system_site_packages=False).create(env_dir)
        py = env_dir / "bin" / "python"
        paths = _paths(py)
        real = os.path.realpath(env_dir)
        assert real in paths, paths
        site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                              capture_output=True, text=True, check=True).stdout.strip()
        assert os.path.realpath(site) in paths
        assert os.path.realpath(sys.base_prefix) in paths  # the interpreter the venv links to
    # and with-vcan0 feeds them to the guest's read-only mounts
    script = (ROOT / "tools" / "with-vcan0").read_text()
    assert 'uml/python-paths' in script and 'ro+=("$d")' in script


@pytest.mark.guest
def test_with_vcan0_runs_the_vcan_suite_from_a_virtualenv_under_tmp():
    with tempfile.TemporaryDirectory(prefix="ehs-venv-", dir="/tmp") as tmp:
        env_dir = Path(tmp) / "venv"
        venv.EnvBuilder(with_pip=True, system_site_packages=False).create(env_dir)
        py = env_dir / "bin" / "python"
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        subprocess.run([str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", "python-can>=4.4",
                        "cantools>=39", "numpy>=1.24", "msgpack>=1.0", "pytest>=7", "hypothesis>=6"],
                       env=env, check=True, timeout=900)
        proc = subprocess.run([str(ROOT / "tools" / "with-vcan0"), str(py), "-m", "pytest", "-m", "vcan", "-q",
                               "-p", "no:cacheprovider", "tests/test_vcan_socketcan.py"],
                              cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
        text = proc.stdout + proc.stderr
        assert "No module named" not in text and "No such file or directory" not in text, text[-3000:]
        assert proc.returncode == 0, text[-3000:]
        assert " passed" in proc.stdout and "skipped" not in proc.stdout, proc.stdout[-2000:]
