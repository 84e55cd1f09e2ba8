"""Weights by name: a local file, a local folder, a known name or a Hugging Face Hub repo id -> a local file.

``locate_weights`` is the one place where a name becomes a path (and, for a published file, its
:class:`KnownWeights` entry: the preset and key filter that tie it to an architecture); ``resolve_weights`` is its
path alone. Hub files go to the Hub cache (``HF_HUB_CACHE``, default ``~/.cache/huggingface/hub``) with a
progress bar; with ``HF_HUB_OFFLINE=1`` or no network a cached copy is used, and a file that is not cached raises
:class:`WeightsNotFoundError` saying what was looked for and how to pass a local path instead. Known weight files
are data (:data:`KNOWN_WEIGHTS`).
"""
from __future__ import annotations

import difflib
import hashlib
import importlib
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["KnownWeights", "KNOWN_WEIGHTS", "WeightsNotFoundError", "ChecksumMismatchError", "resolve_weights",
           "locate_weights", "known_weights", "parse_hub_spec", "sha256_of", "cached_path", "hub_cache_dir"]

#: File suffixes taken for weight files when a folder or a repo is named without a file.
WEIGHT_SUFFIXES = (".safetensors", ".pt", ".pth", ".pytmodel", ".ckpt", ".bin")
_REPO_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class WeightsNotFoundError(FileNotFoundError):
    """Weights that are neither a local file nor obtainable from the Hub (offline, typo, missing file)."""


class ChecksumMismatchError(ValueError):
    """A weight file whose SHA-256 differs from the expected digest."""


@dataclass(frozen=True)
class KnownWeights:
    """One published weight file: where it is, what it is, what it costs and under which terms, and what ties it to
    an architecture (timm's tag and filter).

    ``repo_id`` None: not on the Hub (``url`` says where the authors publish it). ``sha256`` None: digest
    not recorded. ``licence_source`` says where the licence was read, or that it is unverified. ``preset``: the
    GeoUniPS preset the file is, which ``GeoUniPS.from_pretrained`` builds without matching shapes (None: the
    weights of another network or of a part, loaded by ``loader``). ``key_filter``: ``"module:function"`` turning
    the file's state dict into the keys of the module it loads into (:meth:`load_key_filter`).
    """

    name: str
    repo_id: str | None
    filename: str
    description: str
    loader: str
    size: str
    licence: str
    licence_source: str
    sha256: str | None = None
    url: str | None = None
    preset: str | None = None
    key_filter: str | None = None

    def load_key_filter(self) -> Callable[[Any], dict[str, Any]]:
        """The function ``key_filter`` names, imported now: it lives with the module owning the keys, in a layer
        above this one, so only a loader calls this."""
        if self.key_filter is None:
            raise ValueError(f"known weights {self.name!r} name no key filter")
        module, _, function = self.key_filter.partition(":")
        return getattr(importlib.import_module(module), function)


KNOWN_WEIGHTS: tuple[KnownWeights, ...] = (
    KnownWeights(
        name="geounips", repo_id="marcotam2002/geounips", filename="ckpt.pytmodel",
        description="official GeoUniPS (AAAI 2026): VGGT-1B geometry + light branches + decoder",
        loader="GeoUniPS.from_pretrained", size="~5.1 GB (1,274,979,596 fp32 parameters of the 'paper' preset)",
        licence="MIT with a non-commercial clause",
        licence_source="github.com/marcotam2002/geounips LICENSE (its README says plain MIT); the Hub file name "
                       "is the one the README asks for (checkpoint/ckpt.pytmodel), not checked on the Hub",
        url="https://huggingface.co/marcotam2002/geounips (also the authors' Google Drive link in their README)",
        preset="paper", key_filter="geoprior.models.sidecar:filter_geounips_official"),
    KnownWeights(
        name="vggt-1b", repo_id="facebook/VGGT-1B", filename="model.pt",
        description="Meta's VGGT-1B; GeometryBranch.from_vggt reads its aggregator only (heads unread)",
        loader="GeometryBranch.from_vggt", size="~5 GB (aggregator + camera/depth/point/track heads)",
        licence="non-commercial (CC BY-NC 4.0); the separate gated facebook/VGGT-1B-Commercial checkpoint "
                "is licensed for commercial use",
        licence_source="github.com/facebookresearch/vggt README (2025-07-29 update) and LICENSE.txt",
        key_filter="geoprior.branches.aggregator:filter_vggt_1b"),
    KnownWeights(
        name="lino-unips", repo_id="houyuanchen/lino", filename="lino.pth",
        description="LINO-UniPS (Light of Normals) checkpoint for geoprior_adapters.lino_unips",
        loader="geoprior_adapters.lino_unips.load_lino_unips", size="not recorded",
        licence="MIT", licence_source="github.com/houyuanchen111/LINO_UniPS LICENSE (file name from its "
                                      "cache_weight.py / eval.py: weights/lino/lino.pth)",
        key_filter="geoprior_adapters.lino_unips:filter_lino_unips"),
    KnownWeights(
        name="sdm-unips", repo_id=None, filename="normal/nml.pytmodel",
        description="SDM-UniPS (CVPR 2023) normal network for geoprior_adapters.sdm_unips",
        loader="geoprior_adapters.sdm_unips.load_sdm_unips", size="not recorded",
        licence="MIT with a non-commercial clause",
        licence_source="github.com/satoshi-ikehata/SDM-UniPS-CVPR2023 LICENSE",
        url="the checkpoint.zip Dropbox link in github.com/satoshi-ikehata/SDM-UniPS-CVPR2023 README",
        key_filter="geoprior.baselines.sdm_unips:filter_sdm_unips"),
    KnownWeights(
        name="uni-msps", repo_id=None, filename="weights (Universal version)",
        description="Uni MS-PS (multi-scale transformer) for geoprior_adapters.uni_msps",
        loader="geoprior_adapters.uni_msps.load_uni_msps", size="not recorded",
        licence="CeCILL-2.1 (unverified)",
        licence_source="unverified: no licence file in the repository text we could read",
        url="the Google Drive links in github.com/Clement-Hardy/Uni-MS-PS README",
        key_filter="geoprior_adapters.uni_msps:filter_uni_msps"),
)


def known_weights(name: str) -> KnownWeights | None:
    """The :data:`KNOWN_WEIGHTS` entry with this name or repo id (case-insensitive), else None."""
    key = name.lower()
    for entry in KNOWN_WEIGHTS:
        if key == entry.name or (entry.repo_id and key == entry.repo_id.lower()):
            return entry
    return None


def hub_cache_dir() -> Path:
    """The Hub cache folder as the environment says now (``HF_HUB_CACHE``, else ``HF_HOME/hub``)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    home = os.environ.get("HF_HOME") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "huggingface")
    return Path(home).expanduser() / "hub"


def _offline() -> bool:
    return os.environ.get("HF_HUB_OFFLINE", "").strip().lower() in ("1", "true", "yes", "on")


def parse_hub_spec(spec: str) -> tuple[str, str | None, str | None]:
    """``[hf://]org/name[@revision][/path/in/repo]`` -> (repo id, revision, file). Raises ValueError."""
    text = spec.removeprefix("hf://")
    parts = text.split("/")
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise ValueError(f"{spec!r} is not a Hub repo id (expected 'org/name[@revision][/file]')")
    name, at, revision = parts[1].partition("@")
    repo_id = f"{parts[0]}/{name}"
    if not _REPO_ID.match(repo_id) or (at and not revision):
        raise ValueError(f"{spec!r} is not a Hub repo id (expected 'org/name[@revision][/file]')")
    filename = "/".join(parts[2:]) or None
    return repo_id, revision or None, filename


def sha256_of(path: str | Path, chunk: int = 1 << 24) -> str:
    """Hex SHA-256 of a file, read in 16 MiB chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _verify(path: Path, sha256: str | None, origin: str) -> Path:
    if sha256 is None:
        return path
    expected = sha256.lower().removeprefix("sha256:")
    actual = sha256_of(path)
    if actual != expected:
        raise ChecksumMismatchError(
            f"{path} ({origin}): SHA-256 {actual} differs from the expected {expected}; the file is corrupt, "
            "truncated or another version. Delete it and download it again, or check where it came from.")
    return path


def _pick_in_folder(folder: Path, filename: str | None) -> Path:
    if filename is not None:
        path = folder / filename
        if not path.is_file():
            raise WeightsNotFoundError(f"{folder}: no file {filename!r} in this folder")
        return path
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in WEIGHT_SUFFIXES)
    if len(found) == 1:
        return found[0]
    if found:
        what = f"several weight files ({', '.join(p.name for p in found)})"
    else:
        what = f"no weight file ({', '.join(WEIGHT_SUFFIXES)})"
    raise WeightsNotFoundError(f"{folder}: {what}; name one with filename=... or pass the file's path")


def _looks_local(text: str) -> bool:
    """A string meant as a path: absolute, ./ ../ ~, a Windows drive, no slash, or any name ending in a weights
    suffix (``runs/micro/model.safetensors``). A Hub file is named with ``hf://`` or a revision
    (``hf://org/name/file.pt``, ``org/name@rev/file.pt``); ``org/name`` alone is a Hub repo."""
    if text.startswith("hf://"):
        return False
    if text.startswith(("/", "./", "../", "~", "\\")) or re.match(r"^[A-Za-z]:[\\/]", text):
        return True
    if "/" not in text:
        return True
    revision = "@" in text.split("/")[1]
    return text.lower().endswith(WEIGHT_SUFFIXES) and not revision


def cached_path(repo_id: str, filename: str, revision: str | None = None) -> Path | None:
    """The cached copy of a Hub file, or None; never touches the network."""
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(repo_id, filename, cache_dir=hub_cache_dir(), revision=revision)
    return Path(found) if isinstance(found, str) else None


def _cached_repo_ids(cache: Path) -> list[str]:
    if not cache.is_dir():
        return []
    return [d.name[len("models--"):].replace("--", "/", 1) for d in cache.iterdir() if d.name.startswith("models--")]


def _did_you_mean(repo_id: str, cache: Path) -> str:
    candidates = set(_cached_repo_ids(cache)) | {e.repo_id for e in KNOWN_WEIGHTS if e.repo_id}
    candidates.discard(repo_id)
    lowered = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(repo_id.lower(), list(lowered), n=3, cutoff=0.75)
    return f" Did you mean {', '.join(repr(lowered[c]) for c in close)}?" if close else ""


def _local_hint(repo_id: str, filename: str) -> str:
    return (f" To use a copy you already have, pass its path instead of the repo id (a file, or a folder "
            f"holding {filename!r}); to fetch it, run once with network access and without HF_HUB_OFFLINE "
            f"(e.g. `hf download {repo_id} {filename}`).")


def _download(repo_id: str, filename: str | None, revision: str | None) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        GatedRepoError,
        HFValidationError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
        RevisionNotFoundError,
    )

    cache, offline = hub_cache_dir(), _offline()
    where = f"{repo_id}" + (f"@{revision}" if revision else "")
    if filename is None:
        raise WeightsNotFoundError(f"{where}: which file? Pass filename=... (or 'org/name/<file>'); known "
                                   f"names: {', '.join(e.name for e in KNOWN_WEIGHTS)}.")
    try:
        path = hf_hub_download(repo_id, filename, revision=revision, cache_dir=cache, local_files_only=offline)
    except LocalEntryNotFoundError as e:
        reason = "HF_HUB_OFFLINE is set" if offline else f"the Hub could not be reached ({type(e).__name__})"
        repo_cached = (cache / f"models--{repo_id.replace('/', '--')}").is_dir()
        what = (f"file {filename!r} of {where} is not in the Hub cache {cache}" if repo_cached else
                f"{where} is not in the Hub cache {cache} (file {filename!r})")
        raise WeightsNotFoundError(f"{what}, and {reason}.{_did_you_mean(repo_id, cache) if not repo_cached else ''}"
                                   + _local_hint(repo_id, filename)) from None
    except GatedRepoError:
        raise WeightsNotFoundError(f"{where} is gated: accept its terms on huggingface.co and log in "
                                   "(`hf auth login`), or pass a local path.") from None
    except RevisionNotFoundError:
        raise WeightsNotFoundError(f"{repo_id} has no revision {revision!r}.") from None
    except EntryNotFoundError:
        raise WeightsNotFoundError(f"{where} has no file {filename!r}; pass filename=... with one it has.") from None
    except RepositoryNotFoundError:
        raise WeightsNotFoundError(f"no Hub repo {repo_id!r} (or it is private: log in with `hf auth login`)."
                                   + _did_you_mean(repo_id, cache)) from None
    except HFValidationError as e:
        raise WeightsNotFoundError(f"{repo_id!r}: {e}") from None
    return Path(path)


def resolve_weights(name_or_path: str | os.PathLike, *, filename: str | None = None, revision: str | None = None,
                    sha256: str | None = None) -> Path:
    """A local path to the weights named by ``name_or_path``.

    Accepted, in this order: an existing file; an existing folder (its one weight file, or ``filename``);
    a known name (``geounips``, ``vggt-1b``, ``lino-unips``, ... see :data:`KNOWN_WEIGHTS`); a Hub repo id
    ``org/name[@revision]``, or a file in one as ``hf://org/name[@revision]/file`` or ``org/name@revision/file``
    (``filename`` / ``revision`` may be given as arguments instead; a known repo's file is the default). A name
    ending in a weights suffix is otherwise a local path: when it does not exist, it is a missing file.
    ``sha256`` (or the digest recorded for a known file) is verified, else
    :class:`ChecksumMismatchError`. Anything that cannot be found raises :class:`WeightsNotFoundError`
    (a ``FileNotFoundError``) naming what was looked for.
    """
    return locate_weights(name_or_path, filename=filename, revision=revision, sha256=sha256)[0]


def locate_weights(name_or_path: str | os.PathLike, *, filename: str | None = None, revision: str | None = None,
                   sha256: str | None = None) -> tuple[Path, KnownWeights | None]:
    """(:func:`resolve_weights`'s path, the :data:`KNOWN_WEIGHTS` entry of that file): the entry when the name is
    a known name or repo id and the file is the entry's own, None for a local path or another Hub file."""
    text = os.fspath(name_or_path)
    path = Path(text).expanduser()
    if path.is_file():
        return _verify(path, sha256, "local file"), None
    if path.is_dir():
        return _verify(_pick_in_folder(path, filename), sha256, "local folder"), None
    entry = known_weights(text)
    if entry is not None and entry.repo_id is None:
        raise WeightsNotFoundError(f"{entry.name!r} is not on the Hugging Face Hub: download {entry.filename} from "
                                   f"{entry.url} and pass its local path.")
    if entry is None and (isinstance(name_or_path, os.PathLike) or _looks_local(text)):
        raise WeightsNotFoundError(f"checkpoint not found: {text} (no such file or folder; for the Hub give "
                                   "'org/name[@revision]' or 'hf://org/name[@revision]/file'; known names: "
                                   f"{', '.join(e.name for e in KNOWN_WEIGHTS)})")
    if entry is not None:
        repo_id, spec_revision, spec_file = entry.repo_id, None, None
    else:
        repo_id, spec_revision, spec_file = parse_hub_spec(text)
    for label, given, spec in (("filename", filename, spec_file), ("revision", revision, spec_revision)):
        if given is not None and spec is not None and given != spec:
            raise ValueError(f"{text!r} names {label} {spec!r} but {label}={given!r} was passed")
    filename, revision = filename or spec_file, revision or spec_revision
    known = entry or known_weights(repo_id)
    if filename is None and known is not None:
        filename = known.filename
    if known is not None and filename != known.filename:
        known = None  # another file of a known repo: not the entry's weights
    if sha256 is None and known is not None:
        sha256 = known.sha256
    path = _download(repo_id, filename, revision)
    return _verify(path, sha256, f"{repo_id}/{filename}"), known
