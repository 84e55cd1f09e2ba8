"""Old paths (docs/architecture.md, "Old import paths"; CHANGELOG.md) still work through 0.2, by one mechanism."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from geoprior._moved import MOVED, MOVED_NAMES, REMOVED_IN

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_path_warns_and_gives_the_new_module(old: str) -> None:
    sys.modules.pop(old, None)
    with pytest.warns(FutureWarning, match=f"{old} has moved to"):
        module = importlib.import_module(old)
    new = MOVED[old]
    if isinstance(new, str):  # the same module object: patching one name patches both
        assert module is importlib.import_module(new)
        assert module.__spec__.name == new  # the import system's bookkeeping is the new module's own
    else:  # a split module: its old path gathers the public names of the parts
        for part in map(importlib.import_module, new):
            assert all(getattr(module, name) is getattr(part, name) for name in part.__all__)


def test_the_new_paths_import_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        for new in {n for value in MOVED.values() for n in ((value,) if isinstance(value, str) else value)}:
            importlib.import_module(new)


@pytest.mark.parametrize("module,name", sorted((m, n) for m, names in MOVED_NAMES.items() for n in names))
def test_an_old_name_warns_and_gives_the_object_at_its_new_home(module: str, name: str) -> None:
    with pytest.warns(FutureWarning, match=f"{module}.{name} has moved to .*removed in geoprior {REMOVED_IN}"):
        old = getattr(importlib.import_module(module), name)
    new_module, _, new_name = MOVED_NAMES[module][name].partition(":")
    assert old is getattr(importlib.import_module(new_module), new_name or name)


def test_every_old_path_is_in_the_changelog() -> None:
    """Issue 35: one list of what goes in which release; the tables and CHANGELOG.md agree."""
    changelog = (REPO / "CHANGELOG.md").read_text()
    import geoprior

    assert f"## {geoprior.__version__}" in changelog and f"removed in {REMOVED_IN}" in changelog
    olds = [*MOVED, *(f"{m}.{n}" for m, names in MOVED_NAMES.items() for n in names)]
    assert [old for old in olds if f"`{old}`" not in changelog] == []


def test_moved_key_filters_keep_their_old_names() -> None:
    from geoprior import checkpoint
    from geoprior.branches.aggregator import filter_vggt_1b
    from geoprior.branches.moge import filter_moge_backbone

    with pytest.warns(FutureWarning, match="moved to geoprior.branches.aggregator.filter_vggt_1b"):
        assert checkpoint.filter_vggt_1b is filter_vggt_1b
    with pytest.warns(FutureWarning):
        assert checkpoint.filter_moge_backbone is filter_moge_backbone
    with pytest.raises(AttributeError, match="no attribute 'not_a_filter'"):
        checkpoint.not_a_filter  # noqa: B018


_RUN_BOTH = """
import runpy, sys
for module, argv in (("geoprior.train.cli", ["train", "--help"]), ("geoprior.train.ablation", ["--help"])):
    sys.argv = [module, *argv]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as done:
        print(f"EXIT {module} {done.code}")
"""


def test_old_command_modules_still_run_as_scripts(tmp_path: Path) -> None:
    """``python -m geoprior.train.cli train ...`` (and render.cli) run the command line with the same arguments;
    ``python -m geoprior.train.ablation`` runs ``geoprior ablation``. Both as ``python -m`` runs them (runpy), in
    one interpreter: the start-up is most of the cost."""
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-W", "ignore::FutureWarning", "-c", _RUN_BOTH], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "EXIT geoprior.train.cli 0" in done.stdout and "EXIT geoprior.train.ablation 0" in done.stdout
    train_help, ablation_help = done.stdout.split("EXIT geoprior.train.cli 0")
    assert "--pixel-samples" in train_help and "--run LABEL=RUN_DIR" in ablation_help
