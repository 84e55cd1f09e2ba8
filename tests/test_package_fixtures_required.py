"""An absent shared fixture skips a test locally and fails it under GEOPRIOR_REQUIRE_FIXTURES=1 (as .ci/run sets)."""
from __future__ import annotations

from pathlib import Path

import pytest
from fixtures_util import REQUIRE_ENV, require_fixture

ROOT = Path(__file__).resolve().parents[1]


def test_absent_fixture_skips_locally(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOPRIOR_FIXTURES", str(tmp_path))
    monkeypatch.delenv(REQUIRE_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match="absent"):
        require_fixture("nothing.json")


def test_absent_fixture_fails_when_required(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEOPRIOR_FIXTURES", str(tmp_path))
    monkeypatch.setenv(REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match="absent"):
        require_fixture("nothing.json")
    (tmp_path / "present.json").write_text("{}")
    assert require_fixture("present.json") == tmp_path


def test_ci_requires_fixtures_and_runs_the_readme_command() -> None:
    script = (ROOT / ".ci" / "run").read_text()
    readme = (ROOT / "README.md").read_text()
    command = 'python -m pip install -q -e ".[test]" && python -m ruff check . && python -m pytest -q'
    assert command in readme and command in script
    assert f"export {REQUIRE_ENV}=1" in script
    assert script.index(f"export {REQUIRE_ENV}=1") < script.index(command)
