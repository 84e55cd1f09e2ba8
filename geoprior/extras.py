"""The optional extras: which package each optional feature needs, and the message when it is missing.

Bottom layer, like :mod:`geoprior.errors`. The core install (``pip install geoprior``) runs every command's
default path; an extra adds one optional feature. :data:`EXTRA_MODULES` mirrors ``[project.optional-dependencies]``
of ``pyproject.toml`` (``tests/test_package_extras.py`` keeps the two equal).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from geoprior.errors import UsageError

__all__ = ["EXTRA_MODULES", "MissingExtra", "missing_extra", "require"]

#: Top-level module -> (the extra that installs it, the feature it serves).
EXTRA_MODULES: dict[str, tuple[str, str]] = {
    "mitsuba": ("render", "rendering training scenes (geoprior render)"),
    "pyamg": ("surface", "fast large surface solves (algebraic multigrid)"),
    "timm": ("timm", "a timm ViT as the frozen geometry backbone (GeometryBranch.from_timm, the *_timm presets)"),
}


class MissingExtra(UsageError):
    """An optional feature was asked for and its extra is not installed (a user error: exit status 1)."""


def _message(module: str, purpose: str | None = None) -> str:
    extra, feature = EXTRA_MODULES[module]
    return (f"{purpose or feature} needs the optional package {module}: "
            f"pip install 'geoprior[{extra}]' (or pip install {module})")


def missing_extra(err: ImportError) -> MissingExtra | None:
    """The :class:`MissingExtra` an ImportError of an extra's module stands for, else None."""
    name = (getattr(err, "name", None) or "").split(".")[0]
    return MissingExtra(_message(name)) if name in EXTRA_MODULES else None


def require(module: str, purpose: str | None = None) -> ModuleType:
    """Import ``module`` (a key of :data:`EXTRA_MODULES`) or raise :class:`MissingExtra` naming its extra."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        if getattr(err, "name", None) and err.name.split(".")[0] != module:
            raise  # the extra is there but one of its own imports failed: a real error, shown as it is
        raise MissingExtra(_message(module, purpose)) from err
