"""Every old path of geoprior 0.1, kept through 0.2 with a FutureWarning and removed in 0.3 (CHANGELOG.md).

The one deprecation mechanism of the distribution (``geoprior`` and ``geoprior_adapters``, released together),
for the three kinds of old path:

- a module that moved (:data:`MOVED`): ``import geoprior.context`` warns and gives the module at its new path, the
  same object (``geoprior.context is geoprior.decoder.context``), so monkeypatching either name patches both; a
  module that was split gathers the public names of its parts;
- a module that ran as a script (:data:`SCRIPTS`): ``python -m geoprior.train.ablation ...`` runs the command line;
- a name that moved out of a module (:data:`MOVED_NAMES`): ``from geoprior.checkpoint import filter_vggt_1b`` warns
  and gives the object from its new module, through the old module's ``__getattr__ = moved_names(__name__)``.

:func:`install` puts the finder on :data:`sys.meta_path` once (``geoprior``'s ``__init__`` calls it). Bottom layer:
nothing here imports the rest of the package (the new paths are looked up by name, when an old one is used).
"""
from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import importlib.util
import sys
import warnings
from collections.abc import Callable
from types import CodeType, ModuleType
from typing import Any

__all__ = ["MOVED", "MOVED_NAMES", "REMOVED_IN", "SCRIPTS", "install", "moved_names"]

#: The release that removes every old path of this module's tables.
REMOVED_IN = "0.3.0"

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
    "geoprior.train.ablation": "geoprior.train.table4",
}


#: old modules that ran as scripts -> the command their ``python -m`` runs now: ``python -m geoprior.render.cli render
#: OUT ...`` is ``geoprior render OUT ...``, ``python -m geoprior.train.ablation ...`` is ``geoprior ablation ...``.
SCRIPTS: dict[str, tuple[str, ...]] = {"geoprior.render.cli": (), "geoprior.train.cli": (),
                                       "geoprior.train.ablation": ("ablation",)}

_SCRIPT = "import sys\nfrom geoprior.cli import main\nsys.exit(main([*{prefix!r}, *sys.argv[1:]]))\n"

#: module -> {old name in it: the module that holds the name now, or "module:new_name" for a renamed one}
MOVED_NAMES: dict[str, dict[str, str]] = {
    "geoprior.checkpoint": {  # key filters moved to the modules owning the keys (timm's checkpoint_filter_fn)
        "filter_geounips_official": "geoprior.models.sidecar",
        "filter_vggt_1b": "geoprior.branches.aggregator",
        "read_moge_file": "geoprior.branches.moge",
        "moge_file_version": "geoprior.branches.moge",
        "moge_encoder_config": "geoprior.branches.moge",
        "filter_moge_backbone": "geoprior.branches.moge",
    },
    "geoprior.cli": {  # library functions the command line used to hold
        "DEMO_WEIGHTS": "geoprior.models.pretrained",
        "default_checkpoint": "geoprior.models.pretrained",
        "load_model": "geoprior.models.pretrained",
        "setting_differences": "geoprior.io.identity",
    },
    "geoprior.io.images": {name: "geoprior.io.normal_maps" for name in (  # the one home of the normal-map codec
        "NormalMap", "decode_normal_map", "encode_normal_map", "read_normal_map", "read_normals", "write_normal_exr",
        "write_normal_npy", "write_normal_png")},
    "geoprior.data.scenes": {  # finding scene folders is data/scene_files.py; io.layouts.LAYOUTS is the output's
        "LAYOUTS": "geoprior.data.scene_files:SCENE_LAYOUTS", "Layout": "geoprior.data.scene_files:SceneLayout",
        **{name: "geoprior.data.scene_files" for name in ("SCENE_LAYOUTS", "SceneLayout", "detect_layout",
                                                          "split_scenes")}},
    "geoprior.data": {"LAYOUTS": "geoprior.data.scene_files:SCENE_LAYOUTS"},
    "geoprior.render.scene": {  # render/scene.py held the variant probe, the sampling and the rendering
        **{name: "geoprior.render.renderer" for name in ("RenderResult", "build_mitsuba_scene", "mitsuba_shapes",
                                                         "render_scene", "scale_images")},
        "AUTO_VARIANTS": "geoprior.render.variants", "choose_variant": "geoprior.render.variants"},
    # every command's handler is named _cmd_<command>; the public "run" of three of them was the odd one out
    "geoprior.cli.render": {"run": "geoprior.cli.render:_cmd_render"},
    "geoprior.cli.train": {"run": "geoprior.cli.train:_cmd_train"},
    "geoprior.cli.ablation": {"run": "geoprior.cli.ablation:_cmd_ablation"},
    # the adapters' test stand-ins live in their test support package (as torch.testing), not beside the adapters
    "geoprior_adapters.lino_unips": {"LinoUniPSStandIn": "geoprior_adapters.testing"},
    "geoprior_adapters.uni_msps": {"UniMSPSStandIn": "geoprior_adapters.testing",
                                   "UniMSPSDriverStandIn": "geoprior_adapters.testing"},
}


def _warn(old: str, new: str) -> None:
    warnings.warn(f"{old} has moved to {new}; the old path is removed in geoprior {REMOVED_IN} (CHANGELOG.md)",
                  FutureWarning, stacklevel=3)


def moved_names(module: str) -> Callable[[str], Any]:
    """A module ``__getattr__`` giving the names :data:`MOVED_NAMES` lists for ``module``, with the warning."""
    table = MOVED_NAMES[module]

    def __getattr__(name: str) -> Any:
        if name not in table:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        new_module, _, new_name = table[name].partition(":")  # "module" (same name) or "module:new_name"
        new_name = new_name or name
        _warn(f"{module}.{name}", f"{new_module}.{new_name}")
        return getattr(importlib.import_module(new_module), new_name)

    return __getattr__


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
        _warn(spec.name, where)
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
        if fullname not in SCRIPTS:
            return None
        return compile(_SCRIPT.format(prefix=SCRIPTS[fullname]), fullname, "exec")

    def exec_module(self, module: ModuleType) -> None:
        """Nothing to run (the module was imported at its new path); the import system has just set the module's
        ``__spec__`` to the old name's, so it is put back."""
        if module.__name__ in self._specs:
            module.__spec__ = self._specs[module.__name__]


def install() -> None:
    """Put the finder on :data:`sys.meta_path` (once)."""
    if not any(isinstance(finder, _MovedFinder) for finder in sys.meta_path):
        sys.meta_path.append(_MovedFinder())
