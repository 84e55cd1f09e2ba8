"""Finding user asset files (meshes, HDRIs) in a folder, in a machine-independent order."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["list_files"]


def list_files(folder: str | Path, extensions: Sequence[str], what: str) -> list[Path]:
    """Files under ``folder`` (recursive) with one of ``extensions``, sorted so a seed picks the same file on
    every machine. Raises FileNotFoundError for a missing folder and ValueError when nothing matches."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: {what} folder does not exist")
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in extensions)
    if not files:
        raise ValueError(f"{folder}: no {'/'.join(extensions)} files found")
    return files
