"""Read a SOAR task folder (real WidowX rollouts, processed proprioception).

Layout of a processed SOAR task folder::

    <task_dir>/
      meta.json                 scene id/name, canonical task, counts of success/failure
      success/ proprio.npy      float32 [n, 100, 7]  end-effector x, y, z, roll, pitch, yaw, gripper
               masks.npy        bool    [n, 100]     valid timesteps
               returns.npy      float   [n]          1.0
      failure/ ...              same files, returns 0.0

Only the valid (masked-in) timesteps of each rollout are stored, in time order; a mask
need not be a contiguous prefix (masked-in steps are then concatenated in order). A
rollout with no valid step is dropped (counted in ``metadata``); a task must keep at
least one successful and one failed rollout (success-vs-failure labels need both).
Successful rollouts come first, then failed ones. Rewards are all zeros: SOAR
preferences come from the per-trajectory ``success`` flag. ``actions.npy`` and
``sources.json`` are not read.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from .base import DatasetError, TrajectoryDataset, read_json_object

__all__ = ["load_soar", "is_soar_dir"]

log = logging.getLogger(__name__)

PROPRIO_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


def is_soar_dir(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a folder with ``success/`` and ``failure/`` subfolders."""
    p = Path(path)
    try:
        return p.is_dir() and (p / "success").is_dir() and (p / "failure").is_dir()
    except OSError:
        return False


def _load_npy(path: Path, field: str) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing file (field '{field}')")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot be read as a .npy array (field '{field}': {exc})") from exc


def _load_split(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(proprio [n, H, D] float32, masks [n, H] bool, returns [n] float64)`` of one split."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: missing folder (a SOAR task needs success/ and failure/)")
    proprio = _load_npy(folder / "proprio.npy", "proprio")
    masks = _load_npy(folder / "masks.npy", "masks")
    returns = _load_npy(folder / "returns.npy", "returns")
    pf, mf, rf = folder / "proprio.npy", folder / "masks.npy", folder / "returns.npy"
    if proprio.ndim != 3:
        raise DatasetError(f"{pf}: field 'proprio' must be 3-D [n, horizon, dim], got shape {proprio.shape}")
    if proprio.dtype.kind not in "biuf":
        raise DatasetError(f"{pf}: field 'proprio' has non-numeric dtype {proprio.dtype}")
    if proprio.shape[2] == 0:
        raise DatasetError(f"{pf}: field 'proprio' has shape {proprio.shape}: no state features (dim 0)")
    if masks.shape != proprio.shape[:2]:
        raise DatasetError(
            f"{mf}: field 'masks' has shape {masks.shape}, expected {proprio.shape[:2]} (first two dims of 'proprio' in {pf.name})"
        )
    if masks.dtype != bool:
        if masks.dtype.kind not in "biuf" or not np.all(np.isin(masks, (0, 1))):
            raise DatasetError(f"{mf}: field 'masks' must be boolean (or 0/1), got dtype {masks.dtype}")
        masks = masks.astype(bool)
    if returns.dtype.kind not in "biuf":
        raise DatasetError(f"{rf}: field 'returns' has non-numeric dtype {returns.dtype}")
    returns = returns.reshape(-1) if returns.ndim == 2 and returns.shape[1] == 1 else returns
    if returns.shape != (proprio.shape[0],):
        raise DatasetError(
            f"{rf}: field 'returns' has shape {returns.shape}, expected ({proprio.shape[0]},) (one per rollout in {pf.name})"
        )
    valid = proprio[masks]
    if not np.all(np.isfinite(valid)):
        n_idx, t_idx = np.argwhere(masks)[np.flatnonzero(~np.all(np.isfinite(valid), axis=-1))[0]]
        raise DatasetError(
            f"{pf}: field 'proprio' has a non-finite value (NaN/inf) at rollout {int(n_idx)}, step {int(t_idx)}"
        )
    if not np.all(np.isfinite(returns)):
        raise DatasetError(f"{rf}: field 'returns' has a non-finite value (NaN/inf)")
    return proprio.astype(np.float32, copy=False), masks, returns.astype(np.float64)


def _valid_steps(splits: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> tuple[list, list, list, dict, int, bool]:
    """Each rollout's masked-in steps in time order (rollouts with none dropped): parts,
    lengths, success flags, rollouts kept per split, number dropped, whether every mask is
    a contiguous prefix."""
    obs_parts, lengths, success = [], [], []
    n_dropped, all_prefix = 0, True
    kept = {"success": 0, "failure": 0}
    for split, (proprio, masks, _returns) in splits.items():
        L = masks.sum(axis=1)
        # a mask is a contiguous prefix iff its first L entries are all True
        prefix = np.all(masks == (np.arange(masks.shape[1])[None, :] < L[:, None]), axis=1)
        all_prefix &= bool(np.all(prefix))
        for i in range(proprio.shape[0]):
            if L[i] == 0:
                n_dropped += 1
                continue
            obs_parts.append(proprio[i][masks[i]])
            lengths.append(int(L[i]))
            success.append(split == "success")
            kept[split] += 1
    return obs_parts, lengths, success, kept, n_dropped, all_prefix


def load_soar(task_dir: str | os.PathLike[str], *, name: str | None = None) -> TrajectoryDataset:
    """Load one SOAR task folder.

    Args:
        task_dir: the folder holding ``meta.json``, ``success/`` and ``failure/``.
        name: dataset name; defaults to ``meta.json``'s ``task_slug`` (or the folder name).

    Returns:
        A :class:`TrajectoryDataset` with ``kind="soar"``: observations float32
        ``[T, 7]`` (valid steps only), rewards float32 zeros ``[T]``, ``success`` bool
        ``[N]`` (True for rollouts from ``success/``, listed first). ``metadata`` holds
        ``meta.json``'s content under ``meta`` and its top-level keys, plus
        ``num_success``, ``num_failure``, ``num_dropped_empty``, ``horizon``,
        ``masks_all_prefix`` and ``proprio_fields``.

    Raises:
        DatasetError: missing folders/files, shape mismatches between proprio, masks and
            returns, non-numeric or non-finite values, no usable success or no usable
            failure; the message names the file (or folder) and the field.
    """
    p = Path(task_dir)
    if not p.is_dir():
        raise DatasetError(f"{p}: no such directory (expected a SOAR task folder with success/ and failure/)")
    meta: dict[str, Any] = {}
    meta_path = p / "meta.json"
    if meta_path.is_file():
        meta = read_json_object(meta_path, "task metadata")
    else:
        log.warning("%s: no meta.json; metadata will only hold counts", p)

    for split in ("success", "failure"):
        if not (p / split).is_dir():
            raise DatasetError(f"{p / split}: missing folder (a SOAR task needs success/ and failure/)")
    splits = {s: _load_split(p / s) for s in ("success", "failure")}
    dims = {s: v[0].shape[2] for s, v in splits.items()}
    if dims["success"] != dims["failure"]:
        raise DatasetError(
            f"{p / 'failure' / 'proprio.npy'}: field 'proprio' has dimension {dims['failure']}, "
            f"but {p / 'success' / 'proprio.npy'} has {dims['success']}"
        )

    obs_parts, lengths, success, kept, n_dropped, all_prefix = _valid_steps(splits)
    if not lengths:
        raise DatasetError(f"{p}: no rollout has a valid timestep (all masks empty)")
    if min(kept.values()) == 0:
        raise DatasetError(
            f"{p}: a SOAR task needs at least one success and one failure with a valid timestep; "
            f"found {kept['success']} in success/ and {kept['failure']} in failure/ "
            f"({n_dropped} rollout(s) with an all-False 'masks' dropped)"
        )

    counts = meta.get("counts") if isinstance(meta.get("counts"), dict) else None
    if counts is not None:
        for split in ("success", "failure"):
            n_file = splits[split][0].shape[0]
            if split in counts and counts[split] != n_file:  # informative only: a mismatch is logged
                log.warning("%s: meta.json counts %s=%s but %s has %d rollouts", p, split, counts[split], split, n_file)

    lengths_a = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]]).astype(np.int64)
    obs = np.concatenate(obs_parts, axis=0).astype(np.float32)
    md: dict[str, Any] = {k: v for k, v in meta.items() if k not in ("meta",)}
    md.update(
        {
            "format": "soar",
            "path": str(p),
            "meta": meta,
            "num_success": kept["success"],
            "num_failure": kept["failure"],
            "num_dropped_empty": n_dropped,
            "horizon": int(splits["success"][0].shape[1]),
            "masks_all_prefix": all_prefix,
            "proprio_fields": list(PROPRIO_FIELDS) if obs.shape[1] == len(PROPRIO_FIELDS) else None,
        }
    )
    ds_name = name or meta.get("task_slug") or p.name
    return TrajectoryDataset(
        name=str(ds_name),
        observations=obs,
        rewards=np.zeros(obs.shape[0], dtype=np.float32),
        starts=starts,
        lengths=lengths_a,
        success=np.asarray(success, dtype=bool),
        kind="soar",
        source=str(p),
        metadata=md,
    )
