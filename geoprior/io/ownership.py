"""What a command may delete or replace: only files it wrote and recorded, never an input or a user's file.

Three rules, the same for every command that writes into a folder:

- an output folder that is, contains or lies inside an input folder is refused before anything runs
  (:func:`refuse_overlap`), whatever the spelling (``.``, ``..``, symlinks, trailing slashes, case on a
  case-insensitive file system: folders are compared by identity, ``os.path.samefile``);
- a result folder is ours when its ``result.json`` lists the files it wrote (``"outputs"``, the manifest, written
  atomically with the result); ``--overwrite`` replaces those and nothing else: a file of the user's in the same
  folder is carried into the new result as it is (a hard link: same bytes, same inode, :func:`carry_foreign`), and a
  folder without our manifest is never emptied (:func:`owned_outputs` raises);
- names that would collide with a layout's own folders are refused up front (:func:`check_object_names`).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path

from geoprior.errors import UsageError

__all__ = ["PENDING", "RESULT_FILE", "carry_foreign", "check_object_names", "check_shared_targets", "overlap",
           "owned_outputs", "publish_pending", "refuse_overlap"]

#: The manifest of a result folder: result.json, whose "outputs" lists every file the result wrote.
RESULT_FILE = "result.json"
#: A hidden folder inside a result folder holding files still to be moved into a shared layout folder.
PENDING = ".pending"
#: Longest file name (bytes) most file systems take.
_NAME_MAX = 255


def _existing_ancestors(path: Path) -> list[Path]:
    """``path`` (absolute, ``..`` applied lexically after resolving what exists) and its parents that exist."""
    path = Path(os.path.abspath(path))
    return [p for p in (path, *path.parents) if p.exists()]


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(inner: Path, outer: Path) -> bool:
    """True when ``inner`` is ``outer`` or lies below it (``outer`` must exist to contain anything)."""
    if not Path(outer).exists():
        return False
    return any(_same(p, outer) for p in _existing_ancestors(Path(os.path.realpath(inner))) + _existing_ancestors(
        Path(inner)))


def overlap(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> str | None:
    """How folders ``a`` and ``b`` overlap: ``"is"``, ``"inside"`` (a lies in b), ``"contains"`` (b lies in a), or
    None. Existing parts are compared by file identity, so links, ``..`` and case do not hide an overlap."""
    a, b = Path(a), Path(b)
    a_in_b, b_in_a = _inside(a, b), _inside(b, a)
    if a_in_b and b_in_a:
        return "is"
    return "inside" if a_in_b else "contains" if b_in_a else None


def refuse_overlap(output: str | os.PathLike[str], inputs: Iterable[str | os.PathLike[str]],
                   what: str = "output folder") -> None:
    """UsageError if ``output`` is, contains or lies inside any of ``inputs`` (checked before anything runs)."""
    words = {"is": "is the input folder", "inside": "lies inside the input folder",
             "contains": "contains the input folder"}
    for source in inputs:
        how = overlap(output, source)
        if how is not None:
            raise UsageError(f"{what} {output} {words[how]} {source}: results would be written among the inputs "
                             "(and --overwrite could replace them); choose an output folder outside the input")


def check_object_names(names: Sequence[str], reserved: Iterable[str] = (), suffixes: Iterable[str] = ()) -> None:
    """UsageError for object names that would collide with a layout's own folders (``reserved``, compared without
    case, as a case-insensitive file system would), are hidden (our temporary names start with a dot) or make a
    file name longer than the file system takes once the longest of ``suffixes`` is added."""
    taken = {r.lower() for r in reserved}
    longest = max((len(s.encode()) for s in suffixes), default=0)
    for name in names:
        if not name or name.startswith("."):
            raise UsageError(f"object name {name!r}: an empty or hidden name cannot be a result folder; rename the "
                             "input folder")
        if name.lower() in taken:
            raise UsageError(f"object name {name!r} is one of this layout's own folders ({', '.join(sorted(taken))})"
                             "; rename the input folder")
        if len(name.encode()) + longest > _NAME_MAX:
            raise UsageError(f"object name {name[:40]}... is {len(name.encode())} bytes: with this layout's file "
                             f"names it exceeds the {_NAME_MAX}-byte limit of file names; rename the input folder")


def owned_outputs(dest: Path) -> set[str] | None:
    """The files the result in folder ``dest`` recorded as its own (relative paths), None when ``dest`` does not
    exist or is empty. Raises FileExistsError for a non-empty folder without our manifest: nothing there may be
    replaced, with or without --overwrite."""
    if not dest.exists():
        return None
    if not dest.is_dir() or dest.is_symlink():
        raise FileExistsError(f"{dest}: exists and is not a result folder of geoprior's; nothing was changed (move "
                              "it away or choose another output folder)")
    if not any(dest.iterdir()):
        return None
    try:
        record = json.loads((dest / RESULT_FILE).read_text())
    except (OSError, ValueError):
        record = None
    outputs = record.get("outputs") if isinstance(record, dict) else None
    if not isinstance(outputs, list) or not all(isinstance(o, str) for o in outputs):
        raise FileExistsError(f"{dest}: exists and holds no result of geoprior's ({RESULT_FILE} listing its "
                              "outputs), so nothing in it is replaced, even with --overwrite; move it away or "
                              "choose another output folder")
    return set(outputs) | {RESULT_FILE}


def _relative_files(folder: Path) -> list[str]:
    found = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for name in sorted(files) + [d for d in dirs if os.path.islink(os.path.join(root, d))]:
            found.append(os.path.relpath(os.path.join(root, name), folder))
        dirs[:] = [d for d in dirs if not os.path.islink(os.path.join(root, d))]
    return found


def carry_foreign(dest: Path, staged: Path, owned: set[str]) -> list[str]:
    """Hard-link every file of ``dest`` that is not in ``owned`` (nor our :data:`PENDING` folder) into ``staged``
    at the same relative path, so swapping ``staged`` in for ``dest`` keeps them byte for byte -> their paths.

    Raises FileExistsError, before anything changed, when the new result would replace one of them or when this
    file system has no hard links (then they cannot be kept atomically)."""
    foreign = [rel for rel in _relative_files(dest) if rel not in owned and rel.split(os.sep)[0] != PENDING]
    clash = [rel for rel in foreign if os.path.lexists(staged / rel)]
    if clash:
        raise FileExistsError(f"{dest}: {', '.join(clash[:4])} not written by geoprior, and the new result would "
                              "replace them; move them away (nothing was changed)")
    for rel in foreign:
        source, target = dest / rel, staged / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if source.is_symlink():
            os.symlink(os.readlink(source), target)
            continue
        try:
            os.link(source, target)
        except OSError as err:
            raise FileExistsError(f"{dest}: holds files not written by geoprior ({', '.join(foreign[:4])}) and "
                                  f"this file system cannot keep them while the result is replaced ({err.strerror})"
                                  "; move them away (nothing was changed)") from None
    return foreign


def check_shared_targets(dest: Path, outputs: Iterable[str], owned: set[str] | None) -> None:
    """FileExistsError when an output outside ``dest`` (``../normal/<view>.png`` of a shared layout) exists and is
    not recorded by the earlier result in ``dest`` (``owned``): it is a user's file or another tool's."""
    for rel in outputs:
        if rel.startswith("../") and os.path.lexists(dest / rel) and rel not in (owned or ()):
            raise FileExistsError(f"{os.path.normpath(dest / rel)}: exists and no result of geoprior's records it, "
                                  "so it is not replaced, even with --overwrite; move it away (nothing was changed)")


def publish_pending(dest: Path) -> list[Path]:
    """Move the files staged in ``dest/.pending/<folder>/`` into the shared ``<folder>/`` beside ``dest`` (each one
    atomically), then remove ``.pending`` -> the published paths. ``dest/result.json`` already records them, so a
    run stopped half-way is recognised as ours and redone."""
    pending = dest / PENDING
    if not pending.is_dir():
        return []
    published = []
    for rel in _relative_files(pending):
        target = dest.parent / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(pending / rel, target)
        published.append(target)
    shutil.rmtree(pending)
    return published
