"""The repo's docs and docstrings point only at the repo (issue 13, item 10): no file
refers to the design notes outside it, every `docs/*.md` named anywhere exists, and the
code locations docs/equations.md gives are real."""

from __future__ import annotations

import importlib
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".dbc", ".cfg", ".txt", ".sh", ""}
# spelled in pieces so that this file does not match itself
FORBIDDEN = ("../" + "shared", "shared" + "/design", "docs/" + "style.md", "/work/" + "shared")


def _repo_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
        files = [ROOT / f for f in out]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk the tree
        files = [p for p in ROOT.rglob("*") if ".git" not in p.parts and "out" not in p.parts]
    return [p for p in files if p.is_file() and p.suffix in TEXT_SUFFIXES and "__pycache__" not in p.parts
            and p.stat().st_size < 2_000_000]


def _text(p: Path) -> str:
    try:
        return p.read_text()
    except UnicodeDecodeError:
        return ""


def test_no_file_refers_to_anything_outside_the_repo():
    bad = [(str(p.relative_to(ROOT)), s) for p in _repo_files() for s in FORBIDDEN if s in _text(p)]
    assert not bad, bad


def test_every_equations_reference_is_the_repos_own():
    bad = []
    for p in _repo_files():
        for m in re.finditer(r"(\S*)equations\.md", _text(p)):
            if not m.group(1).endswith("docs/") and p.relative_to(ROOT).as_posix() not in (
                    "docs/equations.md", "tests/test_docs_refs.py"):
                bad.append((str(p.relative_to(ROOT)), m.group(0)))
    assert not bad, bad
    assert (ROOT / "docs" / "equations.md").is_file()


def test_every_doc_named_anywhere_exists():
    named = set()
    for p in _repo_files():
        named.update(re.findall(r"docs/[A-Za-z0-9_.-]+\.md", _text(p)))
    assert named, "no docs/*.md reference found at all"
    missing = sorted(n for n in named if not (ROOT / n).is_file())
    assert not missing, missing


def test_the_code_locations_of_docs_equations_exist():
    text = (ROOT / "docs" / "equations.md").read_text()
    paths = set(re.findall(r"(?:ehs_hil|sim_target|dbc)/[A-Za-z0-9_/]+\.(?:py|dbc)", text))
    assert len(paths) >= 8
    assert not [p for p in paths if not (ROOT / p).is_file()]
    # `Class.member` names: the class exists in one of the modules the page names, with that member
    modules = [p[:-3].replace("/", ".") for p in paths if p.endswith(".py")]
    loaded = [importlib.import_module(m) for m in modules]
    dotted = set(re.findall(r"`([A-Z][A-Za-z]+)\.([a-z_][a-z0-9_]*)`", text))
    dotted |= set(re.findall(r"\(`?([A-Z][A-Za-z]+)\.([a-z_][a-z0-9_]*)`?\)", text))
    assert len(dotted) >= 8
    for cls, member in dotted:
        owners = [getattr(m, cls) for m in loaded if hasattr(m, cls)]
        assert owners, f"docs/equations.md names {cls}.{member}: no class {cls} in {modules}"
        assert any(hasattr(o, member) or member in getattr(o, "__dataclass_fields__", {}) for o in owners), \
            f"docs/equations.md names {cls}.{member}, which does not exist"
    # plain function names in backticks that the page attributes to code
    for name in ("regularised_sqrt", "step_metrics", "tracking_metrics", "stick_slip_events", "command_metrics",
                 "check_limits", "piston_speed_limits_m_per_s", "check_period_s"):
        assert f"`{name}`" in text
        assert any(hasattr(m, name) for m in loaded), name
