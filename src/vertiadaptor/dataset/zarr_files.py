"""How the dataset store keeps its Zarr arrays: zstd then a crc32c checksum on every chunk, every chunk
written (so a missing chunk always means damage), each array read whole or refused with one line naming
it; group metadata read without zarr, so a damaged folder is reported rather than raised on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

from ..errors import InputError

CODECS = (ZstdCodec(level=0), Crc32cCodec())
"""every chunk: zstd, then a crc32c of the compressed bytes"""
ALL_CHUNKS = {"write_empty_chunks": True}
"""write chunks that hold only the fill value too, so that a missing chunk always means damage"""


def create_array(group, name: str, data: np.ndarray, chunks: tuple[int, ...] | None = None) -> None:
    """``data`` as array ``name`` of ``group``, checksummed (one chunk unless ``chunks``)."""
    data = np.ascontiguousarray(data)
    chunks = tuple(max(1, min(c, s)) for c, s in zip(chunks or data.shape, data.shape))
    group.create_array(name, data=data, chunks=chunks, compressors=CODECS, config=ALL_CHUNKS)


def read_whole(array, what: str, path: Path) -> np.ndarray:
    """Every value of the zarr ``array``: InputError naming ``what`` (the episode or world and the array) and
    ``path`` if a chunk is missing (zarr would return its fill value) or unreadable (truncated, checksum).
    Arrays of stores written before checksums (no crc32c codec) may lack fill-value chunks: not checked."""
    checksummed = any(type(codec) is Crc32cCodec for codec in array.metadata.codecs)
    if checksummed and array.nchunks_initialized != array.nchunks:
        raise InputError(f"{what}: {array.nchunks - array.nchunks_initialized} of {array.nchunks} chunks are "
                         "missing (run `vertiadaptor dataset verify --repair`, then `collect` again)", path)
    try:
        return array[...]
    except Exception as e:  # zstd, crc32c and JSON errors of a damaged chunk
        raise InputError(f"{what}: unreadable chunk ({type(e).__name__}: {e}); run `vertiadaptor dataset verify "
                         "--repair`, then `collect` again", path) from None


def read_metadata(folder: Path) -> dict | None:
    """The parsed ``zarr.json`` of a group or array folder, None if missing or not JSON."""
    try:
        meta = json.loads((folder / "zarr.json").read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def open_arrays(folder: Path, names: tuple[str, ...], what: str) -> dict:
    """The zarr arrays ``names`` of the group at ``folder``; InputError naming ``what`` if zarr refuses
    their metadata."""
    try:
        group = zarr.open_group(folder, mode="r")
        return {name: group[name] for name in names}
    except Exception as e:  # zarr raises several types on malformed metadata
        raise InputError(f"{what}: unreadable metadata ({type(e).__name__}: {e})", folder) from None
