"""Old import paths of modules that moved in the 0.2 layout (docs/architecture.md), kept for one release.

``import geoprior.context`` still works: it warns (FutureWarning, so users see it) and gives the module at its new
path, the same object (``geoprior.context is geoprior.decoder.context``), so monkeypatching either name patches both.
:data:`MOVED` is the whole table; :func:`install` puts the finder on :data:`sys.meta_path` once (``geoprior``'s
``__init__`` calls it). Bottom layer: nothing here imports the rest of the package.
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from types import CodeType, ModuleType

__all__ = ["MOVED", "SCRIPTS", "install"]

#: old dotted path -> new dotted path (the same module object), or several paths whose public names the old path
#: gathers (a module of its own: a module that was split)
MOVED: dict[str, str | tuple[str, ...]] = {
    "geoprior.context": "geoprior.decoder.context",
    "geoprior.synthetic": "geoprior.render.blob",
    "geoprior.transforms": ("geoprior.data.transforms", "geoprior.data.official"),
    "geoprior.refine": "geoprior.shading.refine",
    "geoprior.demo": "geoprior.cli.demo",
    "geoprior.report": "geoprior.eval.report",
    "geoprior.io.datasets": "geoprior.io.objects",
    "geoprior.data.datasets": "geoprior.data.scenes",
    "geoprior.models.presets": "geoprior.presets",
    "geoprior.surface.cli": "geoprior.cli.integrate",
    "geoprior.render.cli": "geoprior.cli.render",
    "geoprior.train.cli": "geoprior.cli.train",
    "geoprior.train.geometry": "geoprior.train.geometry_task",
    "geoprior.surface.camera": "geoprior.surface.projection",
    "geoprior.baselines.vggt_depth.camera": "geoprior.baselines.vggt_depth.camera_head",
    "geoprior.train.loop": ("geoprior.train.settings", "geoprior.train.model_setup", "geoprior.train.ps",
                            "geoprior.train.engine"),
}


#: old command modules that ran as scripts (``python -m geoprior.render.cli render OUT ...``): they still do, as the
#: ``geoprior`` command line given the same arguments.
SCRIPTS = ("geoprior.render.cli", "geoprior.train.cli")

_SCRIPT = "import sys\nfrom geoprior.cli import main\nsys.exit(main(sys.argv[1:]))\n"


class _MovedFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old names of :data:`MOVED` and loads each as its new module."""

    def __init__(self) -> None:
        self._specs: dict[str, importlib.machinery.ModuleSpec | None] = {}

    def find_spec(self, fullname: str, path=None, target=None) -> importlib.machinery.ModuleSpec | None:
        if fullname not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> ModuleType:
        new = MOVED[spec.name]
        where = new if isinstance(new, str) else " and ".join(new)
        warnings.warn(f"{spec.name} has moved to {where}; the old path goes in the next release", FutureWarning,
                      stacklevel=2)
        if isinstance(new, str):
            module = importlib.import_module(new)
            self._specs[module.__name__] = module.__spec__
            return module
        merged = ModuleType(spec.name, f"Deprecated: the public names of {where}.")
        for name in new:
            part = importlib.import_module(name)
            for attr in getattr(part, "__all__", ()):
                setattr(merged, attr, getattr(part, attr))
        return merged

    def get_code(self, fullname: str) -> CodeType | None:
        """What ``python -m OLD_NAME`` runs: the command line, for the old command modules of :data:`SCRIPTS`."""
        return compile(_SCRIPT, fullname, "exec") if fullname in SCRIPTS else None

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run (the module was imported at its new path); the import system has just set the module's
        ``__spec__`` to the old name's, so it is put back."""
        if module.__name__ in self._specs:
            module.__spec__ = self._specs[module.__name__]


def install() -> None:
    """Put the finder on :data:`sys.meta_path` (once)."""
    if not any(isinstance(finder, _MovedFinder) for finder in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
