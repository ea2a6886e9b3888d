"""SHA-256 checksums of a file's arrays and metadata (the ``prefekf_checksums`` record of
:mod:`prefekf.data.datasets.d4rl_hdf5`): computed when a file is written, checked when it is
read back, so content changed after writing is refused with the field named."""

from __future__ import annotations

import hashlib
from typing import Any, Mapping

import numpy as np

from .base import DatasetError

__all__ = ["dataset_sha256", "checksum_record", "verify_checksums"]


def dataset_sha256(arr: np.ndarray) -> str:
    """SHA-256 (hex) of one array: ``dtype.str``, shape, then its C-order bytes, little-endian.

    The header makes a reshaped or re-typed array with the same bytes hash differently.
    """
    a = np.asarray(arr)
    if a.dtype.kind in "OUSV":
        raise TypeError(f"cannot checksum an array of dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
    h = hashlib.sha256(f"{a.dtype.str}|{a.shape}|".encode())
    h.update(a.reshape(-1).view(np.uint8))  # also for 0-d and empty arrays
    return h.hexdigest()


def checksum_record(arrays: Mapping[str, np.ndarray], metadata_json: str) -> dict[str, Any]:
    """The ``prefekf_checksums`` record of a file holding ``arrays`` and this metadata."""
    return {
        "algorithm": "sha256",
        "datasets": {k: dataset_sha256(arrays[k]) for k in sorted(arrays)},
        "metadata": hashlib.sha256(metadata_json.encode()).hexdigest(),
    }


def verify_checksums(where: str, arrays: Mapping[str, np.ndarray], record: Mapping[str, Any], metadata_json: Any,
                     metadata_attr: str) -> None:
    """Check ``arrays`` (every dataset of the file, by name) and the metadata string against
    a :func:`checksum_record`; DatasetError naming the first field that does not match."""
    expected = record["datasets"]
    for k in sorted(arrays):
        try:
            ok = dataset_sha256(arrays[k]) == expected[k]
        except TypeError:
            ok = False
        if not ok:
            raise DatasetError(f"{where}: field '{k}' does not match its checksum (the data changed after writing)")
    if not isinstance(metadata_json, str) or hashlib.sha256(metadata_json.encode()).hexdigest() != record.get("metadata"):
        raise DatasetError(f"{where}: attribute '{metadata_attr}' does not match its checksum (changed after writing)")
