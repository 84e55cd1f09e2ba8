"""Content hashes of files: what a result's identity compares instead of names, sizes and times.

One hash for every file a result depends on (the images and companions a reader takes, the checkpoint):
XXH3-128 (:mod:`xxhash`), tens of GB/s, so reading the file costs more than hashing it. It tells apart
files, not adversaries: it is no defence against a file made to collide. ``benchmarks/content_hash.py`` measures
it; docs/performance.md has the figures.
"""

from __future__ import annotations

import os
from pathlib import Path

import xxhash

__all__ = ["HASH_NAME", "file_digest"]

#: The name recorded beside each digest, so that a digest of another algorithm never compares equal.
HASH_NAME = "xxh3_128"

_CHUNK = 8 << 20  # 8 MiB reads: large enough to keep the hash busy, small enough for any machine


def file_digest(path: str | os.PathLike[str]) -> str:
    """``"xxh3_128:<32 hex digits>"`` of the bytes of ``path`` (a link is followed). Raises OSError naming the
    file when it cannot be read."""
    hasher = xxhash.xxh3_128()
    buffer = bytearray(_CHUNK)
    view = memoryview(buffer)
    try:
        with open(path, "rb", buffering=0) as file:
            while True:
                count = file.readinto(buffer)
                if not count:
                    break
                hasher.update(view[:count])
    except OSError as err:
        raise OSError(f"{Path(path)}: cannot be read for its content hash ({err.strerror or err})") from None
    return f"{HASH_NAME}:{hasher.hexdigest()}"
