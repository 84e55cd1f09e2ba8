"""Checkpoint reading and strict loading: one pure filter function per weight source."""
from __future__ import annotations

import logging
import pickle
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import torch
from torch import Tensor, nn

from geoprior._moved import moved_names

__all__ = ["CheckpointError", "read_state_dict", "read_weights_file", "state_dict_of", "state_dict_from",
           "strip_prefix", "check_state_dict", "load_strict", "assign_state_dict", "parameters_on_meta",
           "safetensors_metadata", "save_safetensors"]


_SHOW = 12
_logger = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A weight file that cannot be read, or whose tensors do not match the model exactly."""


def _torch_load(path: Path, mmap: bool):
    if mmap:
        try:
            return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError as e:  # legacy (pre-zip) torch files cannot be mapped: read them whole
            if "zipfile" not in str(e) and "mmap" not in str(e):
                raise
            _logger.info("%s: not a zip-format torch file, read without memory mapping", path)
    return torch.load(path, map_location="cpu", weights_only=True)


def read_weights_file(path: str | Path, *, mmap: bool = True) -> object:
    """What a weights file holds, as stored: a ``.safetensors`` file's tensors, or a torch file's top-level object
    (``weights_only=True``, CPU; a training checkpoint or a MoGe file is a dict around its tensors). ``mmap``: as
    :func:`read_state_dict`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load, load_file

            return load_file(str(path), device="cpu") if mmap else load(path.read_bytes())
        return _torch_load(path, mmap)
    except pickle.UnpicklingError as e:
        raise CheckpointError(f"{path}: refused to unpickle (not a plain tensor file; it may run code): {e}") from e
    except Exception as e:  # truncated zip, wrong format, header errors ...
        raise CheckpointError(f"{path}: cannot be read as a checkpoint ({type(e).__name__}: {e})") from e


def state_dict_of(obj: object, *, source: str = "state dict") -> dict[str, Tensor]:
    """The flat key -> tensor mapping in a file's object (:func:`read_weights_file`), a lone ``{"state_dict": ...}``
    or ``{"model": ...}`` wrapper removed; :class:`CheckpointError` naming ``source`` for anything else."""
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, Mapping) and set(obj) == {wrapper} and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{source}: expected a non-empty mapping of tensors, got {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise CheckpointError(f"{source}: entries that are not tensors: {bad[:_SHOW]}")
    return dict(obj)


def read_state_dict(path: str | Path, *, mmap: bool = True) -> dict[str, Tensor]:
    """Flat key -> tensor mapping from ``.safetensors`` or a torch file (``weights_only=True``, CPU).

    ``mmap=True`` (default): the tensors are views of the file mapped copy-on-write, so reading costs no
    memory until a tensor's bytes are used, and tensors never used (e.g. VGGT's heads) are never read.
    Keep the file in place while they are alive (replace it with a rename, never rewrite it in place).
    """
    return state_dict_of(read_weights_file(path, mmap=mmap), source=str(path))


def state_dict_from(source: str | Path | Mapping[str, Tensor], *, filename: str | None = None,
                    revision: str | None = None, sha256: str | None = None) -> tuple[dict[str, Tensor], str]:
    """(tensors, label) from a mapping (used as given) or from weights named as :func:`geoprior.hub.resolve_weights`
    accepts (file, folder, known name, Hub repo id), read memory-mapped."""
    if isinstance(source, Mapping):
        return dict(source), "state dict"
    from .hub import resolve_weights

    path = resolve_weights(source, filename=filename, revision=revision, sha256=sha256)
    return read_state_dict(path), str(path)


def strip_prefix(state_dict: Mapping[str, Tensor], prefix: str = "module.") -> dict[str, Tensor]:
    """Remove a leading ``prefix`` (e.g. DataParallel's ``module.``) from every key that has it."""
    return {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in state_dict.items()}


def check_state_dict(module: nn.Module, state_dict: Mapping[str, Tensor]) -> tuple[list[str], list[str], list[str]]:
    """(missing keys, unexpected keys, 'key: file shape vs model shape' lines) of ``state_dict`` for ``module``."""
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    mismatched = [f"{k}: file {list(v.shape)} vs model {list(expected[k].shape)}"
                  for k, v in state_dict.items() if k in expected and v.shape != expected[k].shape]
    return missing, unexpected, mismatched


def _listing(title: str, items: list[str]) -> str:
    more = f" ... and {len(items) - _SHOW} more" if len(items) > _SHOW else ""
    return f"\n  {title} ({len(items)}): " + ", ".join(items[:_SHOW]) + more


def load_strict(module: nn.Module, state_dict: Mapping[str, Tensor], *, source: str = "state dict",
                dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> nn.Module:
    """Load every tensor exactly; any missing, unexpected or mis-shaped key raises :class:`CheckpointError`.

    A module with parameters on the meta device (built under :func:`parameters_on_meta`) takes the file's
    tensors themselves (:func:`assign_state_dict`, with ``dtype`` / ``device``); otherwise they are copied
    into the existing tensors and ``dtype`` / ``device`` must be None.
    """
    missing, unexpected, mismatched = check_state_dict(module, state_dict)
    if missing or unexpected or mismatched:
        msg = f"{source} does not match {type(module).__name__}:"
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", mismatched)):
            if items:
                msg += _listing(title, items)
        raise CheckpointError(msg)
    if _has_meta(module):
        return assign_state_dict(module, state_dict, source=source, dtype=dtype, device=device)
    if dtype is not None or device is not None:
        raise ValueError("dtype/device apply when loading into a module built under parameters_on_meta(); "
                         "call .to() on a module that already has its memory")
    module.load_state_dict(state_dict, strict=True)
    return module


# ----------------------------------------------------------------------------------- one copy of the weights
def _has_meta(module: nn.Module) -> bool:
    return any(t.is_meta for t in module.parameters()) or any(t.is_meta for t in module.buffers())


@contextmanager
def parameters_on_meta() -> Iterator[None]:
    """Build modules with every parameter on the meta device (no memory, no initialisation cost).

    Buffers and plain tensors made in ``__init__`` (e.g. non-persistent constants) are built as usual, so
    they stay correct; only parameters, which a checkpoint replaces, are left without storage. Fill them
    with :func:`load_strict` / :func:`assign_state_dict`. Not thread-safe: it swaps
    ``nn.Module.register_parameter`` while the block runs.
    """
    original = nn.Module.register_parameter

    def register_on_meta(self: nn.Module, name: str, param: nn.Parameter | None) -> None:
        if param is not None and not param.is_meta:
            param = type(param)(param.detach().to("meta"), requires_grad=param.requires_grad)
        original(self, name, param)

    nn.Module.register_parameter = register_on_meta  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


def _file_mapped_ranges() -> list[tuple[int, int]]:
    """Address ranges of this process that map a regular file (Linux; empty elsewhere)."""
    if not sys.platform.startswith("linux"):
        return []
    ranges = []
    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                fields = line.split(maxsplit=5)
                if len(fields) == 6 and fields[4] != "0" and fields[5].startswith("/"):
                    lo, hi = fields[0].split("-")
                    ranges.append((int(lo, 16), int(hi, 16)))
    except OSError:
        return []
    return ranges


def _release_file_pages(t: Tensor, ranges: list[tuple[int, int]]) -> None:
    """Drop the resident pages of a file-mapped CPU tensor (they are re-read from the file if touched again)."""
    if t.device.type != "cpu" or not ranges or not t.is_contiguous() or t.nbytes == 0:
        return
    start = t.data_ptr()
    end = start + t.nbytes
    if not any(lo <= start and end <= hi for lo, hi in ranges):
        return  # anonymous memory (a caller's tensor): never touch it
    import ctypes
    import mmap

    page = mmap.PAGESIZE
    lo, hi = -(-start // page) * page, end // page * page
    if hi > lo:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
        libc.madvise(lo, hi - lo, 4)  # MADV_DONTNEED; clean private file pages come back from the file


def assign_state_dict(module: nn.Module, state_dict: Mapping[str, Tensor], *, source: str = "state dict",
                      dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> nn.Module:
    """Make ``state_dict``'s tensors the module's own (``load_state_dict(assign=True)``), one copy in memory.

    Each tensor takes the module's dtype for that key (or ``dtype``, for floating-point keys) and ``device``
    (default: the module's, CPU for meta). A tensor already right is used as it is (a memory-mapped file
    stays mapped: no copy); one that needs converting is converted alone and, when it is a view of a mapped
    file, its file pages are dropped at once, so a bf16 load from an fp32 file never holds the fp32 weights.
    Keys must have been checked (:func:`load_strict` does); keys absent here keep the module's tensors,
    and any parameter or buffer still on the meta device afterwards raises :class:`CheckpointError`.
    """
    empty = [k for k, v in state_dict.items() if v.is_meta]
    if empty:
        raise CheckpointError(f"{source}: tensors of {type(module).__name__} left without weights (given on the "
                              "meta device, no data):" + _listing("unfilled", empty))
    target_device = torch.device(device) if device is not None else None
    expected = module.state_dict(keep_vars=True)
    ranges = _file_mapped_ranges()
    ready: dict[str, Tensor] = {}
    for key, value in state_dict.items():
        ref = expected.get(key, value)
        want_dtype = dtype if dtype is not None and ref.is_floating_point() else ref.dtype
        want_device = target_device or (torch.device("cpu") if ref.is_meta else ref.device)
        if value.dtype == want_dtype and value.device == want_device:
            ready[key] = value
            continue
        ready[key] = value.to(device=want_device, dtype=want_dtype)
        _release_file_pages(value, ranges)
    module.load_state_dict(ready, strict=False, assign=True)
    left = [n for n, t in (*module.named_parameters(), *module.named_buffers()) if t.is_meta]
    if left:
        raise CheckpointError(f"{source}: tensors of {type(module).__name__} left without weights (still on the "
                              f"meta device):" + _listing("unfilled", left))
    _logger.info("%s: assigned %d tensors", source, len(ready))
    return module


def save_safetensors(module_or_state: nn.Module | Mapping[str, Tensor], path: str | Path, *,
                     overwrite: bool = True, metadata: Mapping[str, str] | None = None) -> Path:
    """Write a state dict as ``.safetensors`` with :func:`geoprior.io.atomic.atomic_write` (whole or not at all);
    ``metadata``: string pairs stored in the file's header (what the weights are, how to run them)."""
    from safetensors.torch import save_file

    from geoprior.io.atomic import atomic_write

    sd = module_or_state.state_dict() if isinstance(module_or_state, nn.Module) else module_or_state
    tensors = {k: v.detach().contiguous().cpu() for k, v in sd.items()}
    header = {str(k): str(v) for k, v in (metadata or {}).items()} or None
    return atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=header), overwrite=overwrite)


def safetensors_metadata(path: str | Path) -> dict[str, str]:
    """The string pairs in a ``.safetensors`` file's header ({} for another kind of file, or none stored)."""
    if Path(path).suffix != ".safetensors" or not Path(path).is_file():
        return {}
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as handle:
            return dict(handle.metadata() or {})
    except Exception as err:  # noqa: BLE001 -- safetensors raises its own error types for a bad header
        raise CheckpointError(f"{path}: unreadable safetensors header ({err})") from None


#: The key filters that moved to the modules owning the keys, at their old names here (deprecated: geoprior._moved).
__getattr__ = moved_names(__name__)
