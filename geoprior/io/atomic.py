"""The one way geoprior puts a result on disk: complete or not at all, with the user's permissions.

Every output (normal maps, masks, previews, ``result.json``, tables, ``.safetensors``, training checkpoints,
``config.json``) goes through :func:`atomic_write` (one file) or :func:`commit_folder` (a folder built aside).
Guarantees, the same for every caller:

- the data are written to a temporary name unique to this call (``mkstemp`` in the destination folder, so two
  writers never share one; short, whatever the length of the final name), flushed and ``fsync``-ed before they
  become visible under the final name;
- the final file gets the mode a plain ``open()`` would give it (``0o666 & ~umask``; folders ``0o777 & ~umask``),
  not the private 0600/0700 of ``mkstemp``/``mkdtemp``;
- without ``overwrite`` an existing destination is never replaced, and the check is atomic: the file is published
  with ``os.link`` (fails if the name exists), a folder with ``os.rename`` (fails on an existing non-empty folder
  or a file);
- with ``overwrite`` a file is swapped in by ``os.replace``; a folder is swapped in two renames and, should the
  second fail, the old folder is put back under its name;
- on any failure (including KeyboardInterrupt) the temporary file or folder is removed and the destination is as
  it was; after success the parent folder is ``fsync``-ed so the new name survives a crash.
"""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_text", "commit_folder", "file_mode", "folder_mode", "publish_file",
           "staging_folder"]

_logger = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]


def _umask() -> int:
    """The process umask (read from /proc where possible; otherwise set and restored at once)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def file_mode() -> int:
    """Mode of a new file under the current umask (``0o666 & ~umask``), as ``open()`` would create it."""
    return 0o666 & ~_umask()


def folder_mode() -> int:
    """Mode of a new folder under the current umask (``0o777 & ~umask``), as ``mkdir`` would create it."""
    return 0o777 & ~_umask()


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as err:  # some file systems cannot fsync folders; the data themselves were synced
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def _short(name: str, limit: int = 32) -> str:
    """A temporary name's readable part: at most ``limit`` characters of ``name``, so that the temporary name stays
    well inside the file-name limit whatever the length of the name the user chose."""
    return name if len(name) <= limit else name[:limit]


def publish_file(tmp: Path, path: Path, overwrite: bool) -> None:
    """Give the finished ``tmp`` the name ``path``: os.replace, or os.link (atomic no-overwrite) then unlink."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it") from None
    except OSError as err:  # no hard links here (some FUSE/SMB mounts): reserve the name exclusively, then replace
        if err.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK, errno.EXDEV):
            raise
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
        except FileExistsError:
            raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it") from None
        os.replace(tmp, path)
        return
    tmp.unlink()


def atomic_write(path: PathLike, write: Callable[[Path], None], *, overwrite: bool = False) -> Path:
    """Call ``write(tmp)`` to fill a fresh temporary file next to ``path``, then publish it as ``path``.

    ``tmp`` keeps the suffix of ``path`` (encoders such as OpenCV pick the format from it). See the module doc for
    the guarantees. Raises FileExistsError (``path`` exists and not ``overwrite``), FileNotFoundError (no parent
    folder) or whatever ``write`` raises; in every case nothing is left under either name.
    """
    path = Path(path)
    if not overwrite and path.exists():  # early, friendly refusal; the atomic check is in publish_file
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path.parent}: output folder does not exist")
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{_short(path.stem)}.",
                                suffix=f".tmp{_short(path.suffix, 16)}")
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, file_mode())
        _fsync_path(tmp)
        publish_file(tmp, path, overwrite)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_path(path.parent)
    _logger.debug("wrote %s", path)
    return path


def atomic_write_text(path: PathLike, text: str, *, overwrite: bool = False) -> Path:
    """:func:`atomic_write` of a UTF-8 text."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"), overwrite=overwrite)


@contextlib.contextmanager
def staging_folder(dest: PathLike) -> Iterator[Path]:
    """A fresh hidden folder next to ``dest`` to build a result in; removed on exit unless committed.

    Use with :func:`commit_folder`: ``with staging_folder(d) as tmp: ...write into tmp...; commit_folder(tmp, d)``.
    """
    dest = Path(dest)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{_short(dest.name)}.partial-"))
    try:
        yield tmp
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def commit_folder(tmp: PathLike, dest: PathLike, *, overwrite: bool = False) -> Path:
    """Publish the finished folder ``tmp`` as ``dest`` (same parent); see the module doc for the guarantees.

    Every file in ``tmp`` is fsync-ed, ``tmp`` gets the umask's folder mode, then it is renamed. Without
    ``overwrite`` an existing ``dest`` (other than an empty folder, which holds nothing to lose) raises
    FileExistsError. With ``overwrite`` the old ``dest`` is moved aside, ``tmp`` renamed in, the old one deleted;
    if the second rename fails the old ``dest`` is renamed back. ``tmp`` is left for the caller to remove on error.
    """
    tmp, dest = Path(tmp), Path(dest)
    for item in sorted(tmp.rglob("*")):
        if item.is_file() and not item.is_symlink():
            _fsync_path(item)
    os.chmod(tmp, folder_mode())
    _fsync_path(tmp)
    try:
        os.rename(tmp, dest)
    except OSError as err:
        exists = isinstance(err, (FileExistsError, NotADirectoryError, IsADirectoryError)) or err.errno in (
            errno.ENOTEMPTY, errno.EEXIST)
        if not exists:
            raise
        if not overwrite:
            raise FileExistsError(f"{dest}: exists; pass overwrite=True (--overwrite) to replace it") from None
        aside = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{_short(dest.name)}.old-"))
        os.rename(dest, aside / dest.name)
        try:
            os.rename(tmp, dest)
        except BaseException:
            os.rename(aside / dest.name, dest)  # put the old result back under its name
            aside.rmdir()
            raise
        shutil.rmtree(aside, ignore_errors=True)
    _fsync_path(dest.parent)
    _logger.debug("committed %s", dest)
    return dest
