"""The dataset fingerprint a run records (``summary.json → dataset.fingerprint``), so a
later use of the run's reward on "its own" dataset can tell that the file changed since —
e.g. relabelled in place — and refuse instead of computing on other data.

The fingerprint is the annotation store's (docs/annotate.md, "The store"): SHA-256 over
the arrays a task is built from, with their dtypes and shapes.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from ..data.datasets import DatasetError

__all__ = ["dataset_fingerprint", "recorded_fingerprint", "check_fingerprint", "FingerprintError"]

_FIELDS = ("observations", "rewards", "starts", "lengths", "success")


class FingerprintError(DatasetError):
    """A dataset is not the one a run was made on; the message names both fingerprints."""


def dataset_fingerprint(ds: Any) -> str:
    """SHA-256 over ``ds``'s observations, rewards, trajectory bounds and success flags
    (each with its dtype and shape; an absent field contributes its name only), and for
    image data the frames' digest (:attr:`~prefekf.data.datasets.images.ImageDataset.frames_digest`)."""
    h = hashlib.sha256()
    for name in _FIELDS:
        a = getattr(ds, name)
        h.update(name.encode())
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    frames = getattr(ds, "frames_digest", None)  # image data: the frames' share (docs/pixels.md)
    if frames is not None:
        h.update(b"frames" + frames.encode())
    return h.hexdigest()


def recorded_fingerprint(summary: dict[str, Any] | None) -> str | None:
    """The fingerprint a run's summary recorded (None for runs written before it was)."""
    dataset = (summary or {}).get("dataset")
    fp = dataset.get("fingerprint") if isinstance(dataset, dict) else None
    return fp if isinstance(fp, str) and fp else None


def check_fingerprint(recorded: str | None, ds: Any, *, where: str, run: str) -> None:
    """FingerprintError (one line naming the dataset and both fingerprints) when ``ds`` is
    not the dataset the run ``run`` recorded; nothing to check without a record."""
    if recorded is None:
        return
    now = dataset_fingerprint(ds)
    if now != recorded:
        raise FingerprintError(f"{where}: changed since run {run} was made on it (fingerprint {recorded[:16]}… recorded, "
                               f"{now[:16]}… now); its learned reward belongs to the data as they were")
