"""The core install runs without the extras (issue 37): every module imports with the extras' packages hidden, the
extras table of ``geoprior.extras`` is ``pyproject.toml``'s, and a module that uses an extra is one
``docs/architecture.md`` names as such."""

from __future__ import annotations

import ast
import importlib.metadata
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import run_cli

from geoprior.extras import EXTRA_MODULES

tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
ARCHITECTURE = (ROOT / "docs" / "architecture.md").read_text()


def _dist_name(requirement: str) -> str:
    return re.split(r"[<>=!~;\[ ]", requirement, maxsplit=1)[0].strip()


def _import_names(dist: str) -> set[str]:
    """Top-level modules a distribution installs (its own name, normalised, when it is not installed here)."""
    key = dist.lower().replace("-", "_")
    found = {module for module, dists in importlib.metadata.packages_distributions().items()
             if any(d.lower().replace("-", "_") == key for d in dists) and not module.startswith("_")}
    return found or {key}


def test_extras_table_is_pyprojects() -> None:
    core = {_dist_name(r).lower() for r in PYPROJECT["dependencies"]}
    assert "scipy" in core, "the shading stage of the default pipeline imports scipy: it is a core dependency"
    features = {name: reqs for name, reqs in PYPROJECT["optional-dependencies"].items() if name != "test"}
    from_pyproject = {}
    for extra, requirements in features.items():
        for dist in map(_dist_name, requirements):
            assert dist.lower() not in core, f"{dist} is core and also in the {extra!r} extra"
            for module in _import_names(dist):
                from_pyproject[module] = extra
    assert from_pyproject == {module: extra for module, (extra, _) in EXTRA_MODULES.items()}
    test_extra = {_dist_name(r).lower() for r in PYPROJECT["optional-dependencies"]["test"]}
    assert {d.lower() for reqs in features.values() for d in map(_dist_name, reqs)} <= test_extra, \
        "the test extra installs every feature extra, so the suite covers them"


_IMPORT_ALL = """
import importlib, json, pkgutil, sys
hidden = json.loads(sys.argv[1])
for name in hidden:
    sys.modules[name] = None  # import name -> ModuleNotFoundError, as on an install without it
failed = {}
for package in ("geoprior", "geoprior_adapters"):
    root = importlib.import_module(package)
    names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
    for name in names:
        if name.rsplit(".", 1)[-1] == "__main__":
            continue  # runs the command line when imported
        try:
            importlib.import_module(name)
        except ImportError as err:
            failed[name] = [getattr(err, "name", None), str(err)]
print(json.dumps({"failed": failed, "leaked": sorted(n for n in hidden if sys.modules.get(n) is not None)}))
"""


def _hidden_modules() -> list[str]:
    optional = PYPROJECT["optional-dependencies"]
    dists = {_dist_name(r) for requirements in optional.values() for r in requirements}
    core = {_dist_name(r).lower() for r in PYPROJECT["dependencies"]}
    return sorted({module for dist in dists if dist.lower() not in core for module in _import_names(dist)})


def test_every_module_imports_with_the_extras_hidden() -> None:
    hidden = _hidden_modules()
    assert {"mitsuba", "pyamg", "pytest"} <= set(hidden) and "threadpoolctl" not in hidden  # core since 0.2
    done = subprocess.run([sys.executable, "-c", _IMPORT_ALL, json.dumps(hidden)], capture_output=True, text=True,
                          cwd=ROOT, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["leaked"] == []
    named = _named_in_architecture("imported at import time")
    unexpected = {module: why for module, why in report["failed"].items() if module not in named}
    assert not unexpected, f"modules that need an extra (or a missing package) to import: {unexpected}"


def _named_in_architecture(column_text: str | None = None) -> set[str]:
    """Module names in the extras table of docs/architecture.md (``column_text``: only rows that contain it)."""
    section = ARCHITECTURE.split("## Core install and optional extras", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    if column_text is not None:
        rows = [row for row in rows if column_text in row]
    return {name for row in rows for name in re.findall(r"`(geoprior[\w.]*)`", row)}


def _modules_using(names: set[str]) -> set[str]:
    found = set()
    for path in sorted((ROOT / "geoprior").rglob("*.py")):
        module = ".".join(("geoprior", *path.relative_to(ROOT / "geoprior").with_suffix("").parts))
        module = module.removesuffix(".__init__")
        if module == "geoprior.extras":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            imported = ([a.name for a in node.names] if isinstance(node, ast.Import)
                        else [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0
                        else [node.args[0].value] if isinstance(node, ast.Call) and getattr(node.func, "id", "")
                        == "require" and node.args and isinstance(node.args[0], ast.Constant) else [])
            if any(name.split(".")[0] in names for name in imported):
                found.add(module)
    return found


def test_modules_using_an_extra_are_the_ones_architecture_names() -> None:
    using = _modules_using(set(EXTRA_MODULES))
    assert "geoprior.render.renderer" in using and "geoprior.surface.linear" in using
    assert using == _named_in_architecture() - {"geoprior.extras"}


def test_render_without_mitsuba_says_which_extra(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "mitsuba", None)
    status, _, stderr = run_cli(capsys, "render", tmp_path / "scenes", "--scenes", "1", "--size", "16")
    assert status == 1 and "Traceback" not in stderr
    assert "pip install 'geoprior[render]'" in stderr and "geoprior render" in stderr
    assert not (tmp_path / "scenes").exists()


def test_an_extra_missing_deep_inside_a_command_is_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """cli.main turns an ImportError of an extra's module, wherever it is raised, into the extra's message."""
    from geoprior.cli import demo

    def run_demo(*args: object, **kwargs: object) -> dict:
        import pyamg  # noqa: F401

        return {}

    monkeypatch.setitem(sys.modules, "pyamg", None)
    monkeypatch.setattr(demo, "run_demo", run_demo)
    status, _, stderr = run_cli(capsys, "demo", "-o", tmp_path / "demo")
    assert status == 1 and "pip install 'geoprior[surface]'" in stderr and "Traceback" not in stderr

    def run_demo_core(*args: object, **kwargs: object) -> dict:
        import scipy_is_no_extra  # noqa: F401

        return {}

    monkeypatch.setattr(demo, "run_demo", run_demo_core)
    with pytest.raises(ImportError, match="scipy_is_no_extra"):  # not an extra: a broken install, shown as it is
        run_cli(capsys, "demo", "-o", tmp_path / "demo")
