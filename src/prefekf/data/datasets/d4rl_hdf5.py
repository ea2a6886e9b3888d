"""Read and write trajectory data in the D4RL HDF5 schema.

The D4RL schema is a flat HDF5 file with one row per environment step, all episodes
concatenated::

    observations        float32 [T, obs_dim]      (required)
    actions             float32 [T, act_dim]      (required)
    rewards             float32 [T] (or [T, 1])   (required)
    terminals           bool    [T]               (required; floats are accepted, != 0)
    timeouts            bool    [T]               (optional in old D4RL files)
    next_observations   float32 [T, obs_dim]      (optional)
    infos/qpos          float   [T, nq]           (optional)
    infos/qvel          float   [T, nv]           (optional)

A trajectory ends after every step whose ``terminals`` or ``timeouts`` flag is set; a
trailing run of steps with neither flag (an unfinished episode) is kept as a last
trajectory. Files written by :func:`write_d4rl_hdf5` carry their metadata in the file
attributes (the whole dict as JSON under ``prefekf_metadata`` plus each scalar entry as
its own attribute, for other tools) and a checksum of their content under
``prefekf_checksums``: JSON ``{"algorithm": "sha256", "datasets": {path: hex},
"metadata": hex}`` with one SHA-256 per HDF5 dataset (over its dtype, shape and C-order
little-endian bytes, see :func:`dataset_sha256`) and one over the ``prefekf_metadata``
string. ``load_d4rl_hdf5(..., verify_checksum=True)`` recomputes them and refuses a file
whose content changed after it was written, naming the field; the built-in dataset
cache uses this. Files from other tools need no checksum.

A dataset without rewards (a user's own trajectories, labelled by a person) is read
with ``require_rewards=False``; its ``rewards`` are then ``None``.
"""

from __future__ import annotations

import io
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .base import DatasetError, TrajectoryDataset
from .cache import os_reason
from .checksums import checksum_record, dataset_sha256, verify_checksums

__all__ = ["CHECKSUM_ATTR", "dataset_sha256", "load_d4rl_hdf5", "write_d4rl_hdf5", "split_episodes"]

log = logging.getLogger(__name__)

METADATA_ATTR = "prefekf_metadata"
CHECKSUM_ATTR = "prefekf_checksums"
_REQUIRED = ("observations", "actions", "rewards", "terminals")
_OPTIONAL = ("timeouts", "next_observations", "infos/qpos", "infos/qvel")


def split_episodes(ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory bounds from per-step end flags.

    Args:
        ends: bool ``[T]``; ``ends[t]`` is true when a trajectory ends after step ``t``.

    Returns:
        ``(starts, lengths)``, int64 ``[N]`` each. A trailing run of steps after the last
        true flag is kept as a final (unfinished) trajectory.
    """
    ends = np.asarray(ends, dtype=bool)
    T = ends.shape[0]
    stops = np.flatnonzero(ends) + 1  # exclusive end index of each finished trajectory
    if stops.size == 0 or stops[-1] != T:
        stops = np.append(stops, T)
    starts = np.concatenate([[0], stops[:-1]]).astype(np.int64)
    lengths = (stops - starts).astype(np.int64)
    return starts, lengths


def _read_verified(f: Any, where: str) -> dict[str, np.ndarray]:
    """Every dataset of an open file, after checking it against ``prefekf_checksums``.

    Raises:
        DatasetError: no checksum attribute, an unreadable checksum record, a dataset
            added, missing or changed, or changed metadata; the message names the field.
    """
    import h5py

    if CHECKSUM_ATTR not in f.attrs:
        raise DatasetError(f"{where}: no checksum (attribute '{CHECKSUM_ATTR}' missing)")
    try:
        rec = json.loads(_jsonable(f.attrs[CHECKSUM_ATTR]))
        expected = rec["datasets"]
        if rec.get("algorithm") != "sha256" or not isinstance(expected, dict):
            raise ValueError("unknown layout")
    except (TypeError, ValueError, KeyError) as exc:
        raise DatasetError(f"{where}: attribute '{CHECKSUM_ATTR}' is not a valid checksum record ({exc})") from exc
    names: list[str] = []
    f.visititems(lambda k, obj: names.append(k) if isinstance(obj, h5py.Dataset) else None)
    odd = sorted(set(names) ^ set(expected))
    if odd:
        state = "is not in the checksum record (added after writing)" if odd[0] in names else "is missing"
        raise DatasetError(f"{where}: field '{odd[0]}' {state} (attribute '{CHECKSUM_ATTR}')")
    arrays = {k: _read_field(f, where, k) for k in sorted(names)}
    verify_checksums(where, arrays, rec, _jsonable(f.attrs.get(METADATA_ATTR, "")), METADATA_ATTR)
    return arrays


def _jsonable(value: Any) -> Any:
    """Convert an HDF5 attribute value to plain JSON-serialisable Python."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            return [_jsonable(v) for v in value.tolist()]
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def _read_field(f: Any, where: str, name: str) -> np.ndarray:
    import h5py

    obj = f.get(name)
    if obj is None:
        raise DatasetError(f"{where}: missing required field '{name}'")
    if not isinstance(obj, h5py.Dataset):
        raise DatasetError(f"{where}: field '{name}' is an HDF5 group, expected a dataset")
    try:
        return np.asarray(obj[()])
    except Exception as exc:  # noqa: BLE001 - h5py raises assorted errors on damaged data
        raise DatasetError(f"{where}: field '{name}' could not be read ({exc})") from exc


def _check_finite(where: str, name: str, arr: np.ndarray) -> None:
    if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DatasetError(f"{where}: field '{name}' has a non-finite value (NaN/inf) at row {int(bad[0])}")


def _read_fields(f: Any, where: str, *, require_rewards: bool, verify_checksum: bool) -> dict[str, np.ndarray]:
    """The schema's fields present in an open file (required ones must be there)."""
    verified = _read_verified(f, where) if verify_checksum else {}
    if require_rewards and "rewards" not in f:
        raise DatasetError(
            f"{where}: missing required field 'rewards' (a dataset without rewards needs require_rewards=False)"
        )
    names = [k for k in _REQUIRED if k != "rewards" or "rewards" in f] + [k for k in _OPTIONAL if k in f]
    return {k: verified[k] if k in verified else _read_field(f, where, k) for k in names}


def _check_fields(where: str, fields: dict[str, np.ndarray]) -> None:
    """Shapes, dtypes and finiteness of the fields; ``[T, 1]`` flags/rewards become ``[T]`` in place."""
    obs = fields["observations"]
    if obs.ndim != 2:
        raise DatasetError(f"{where}: field 'observations' must be 2-D [T, obs_dim], got shape {obs.shape}")
    T = obs.shape[0]
    if T == 0:
        raise DatasetError(f"{where}: field 'observations' is empty")
    if obs.shape[1] == 0:
        raise DatasetError(f"{where}: field 'observations' has shape {obs.shape}: no state features (obs_dim 0)")
    for k, arr in fields.items():
        if arr.ndim == 0 or arr.shape[0] != T:
            rows = arr.shape[0] if arr.ndim else "no"
            raise DatasetError(f"{where}: field '{k}' has {rows} rows, expected {T} (same as 'observations')")
    for k in ("rewards", "terminals", "timeouts"):
        if k in fields:
            a = fields[k]
            if a.ndim == 2 and a.shape[1] == 1:
                a = a[:, 0]
            if a.ndim != 1:
                raise DatasetError(f"{where}: field '{k}' must be 1-D [T], got shape {fields[k].shape}")
            fields[k] = a
    if "next_observations" in fields and fields["next_observations"].shape != obs.shape:
        raise DatasetError(
            f"{where}: field 'next_observations' has shape {fields['next_observations'].shape}, "
            f"expected {obs.shape} (same as 'observations')"
        )
    for k, arr in fields.items():
        if arr.dtype.kind not in "biuf":
            raise DatasetError(f"{where}: field '{k}' has non-numeric dtype {arr.dtype}")
        _check_finite(where, k, arr)


def _open_hdf5(p: Path) -> Any:
    """An open h5py file, or DatasetError naming the file (missing, not HDF5, unreadable)."""
    import h5py

    where = str(p)
    if not p.exists():
        raise DatasetError(f"{where}: no such file")
    if not p.is_file():
        raise DatasetError(f"{where}: not a file (expected a D4RL HDF5 file)")
    try:
        ok = h5py.is_hdf5(p)
    except OSError as exc:
        raise DatasetError(f"{where}: cannot be opened ({exc})") from exc
    if not ok:
        raise DatasetError(f"{where}: not an HDF5 file")
    try:
        return h5py.File(p, "r")
    except OSError as exc:
        raise DatasetError(f"{where}: not a readable HDF5 file ({os_reason(exc)})") from exc


def _file_metadata(where: str, attrs: dict[str, Any], fields: dict[str, np.ndarray], terminals: np.ndarray,
                   timeouts: np.ndarray, has_timeouts: bool) -> dict[str, Any]:
    """The file's own metadata (the JSON attribute) plus what the reader found."""
    file_md: dict[str, Any] = {}
    if METADATA_ATTR in attrs:
        try:
            loaded = json.loads(attrs[METADATA_ATTR])
            if isinstance(loaded, dict):
                file_md = loaded
        except (TypeError, ValueError):
            log.warning("%s: attribute '%s' is not valid JSON; ignored", where, METADATA_ATTR)
    acts = fields["actions"]
    md: dict[str, Any] = {
        **file_md, "format": "d4rl_hdf5", "path": where, "has_timeouts": has_timeouts, "num_terminals": int(terminals.sum()),
        "num_timeouts": int(timeouts.sum()), "trailing_unfinished": bool(not (terminals[-1] or timeouts[-1])),
        "action_dim": int(acts.shape[1]) if acts.ndim == 2 else 1, "optional_fields": [k for k in _OPTIONAL if k in fields],
        "attrs": {k: v for k, v in attrs.items() if k != METADATA_ATTR},
    }
    if not has_timeouts:
        md["note"] = "no 'timeouts' field (older D4RL file): trajectories split at 'terminals' only"
    if "rewards" not in fields:
        md["has_rewards"] = False
    return md


def load_d4rl_hdf5(
    path: str | os.PathLike[str],
    *,
    name: str | None = None,
    require_rewards: bool = True,
    verify_checksum: bool = False,
) -> TrajectoryDataset:
    """Load a D4RL-schema HDF5 file.

    Args:
        path: the ``.hdf5`` / ``.h5`` file.
        name: dataset name; defaults to the file stem.
        require_rewards: when False, a file without a ``rewards`` field is accepted
            and the dataset's ``rewards`` are None.
        verify_checksum: check every dataset against the ``prefekf_checksums``
            attribute written by :func:`write_d4rl_hdf5`; a missing or failing checksum
            is an error.

    Returns:
        A :class:`TrajectoryDataset` with ``kind="d4rl"`` whose observations are float32
        ``[T, obs_dim]`` and rewards float32 ``[T]`` (or None, see ``require_rewards``);
        trajectories are split after each step where ``terminals`` or ``timeouts`` is
        true. ``metadata`` holds the file's metadata (see :func:`write_d4rl_hdf5`) plus
        ``format``, ``has_timeouts``, ``num_terminals``, ``num_timeouts``,
        ``action_dim``, the optional fields present, the raw HDF5 attributes under
        ``attrs``, ``has_rewards: False`` when there are none and
        ``checksum_verified: True`` when ``verify_checksum`` passed.

    Raises:
        DatasetError: missing file, not an HDF5 file, a missing required field,
            mismatched lengths, wrong shapes, non-finite values or (with
            ``verify_checksum``) a failing checksum; the message names the file and the
            field.
    """
    p = Path(path)
    where = str(p)
    with _open_hdf5(p) as f:
        fields = _read_fields(f, where, require_rewards=require_rewards, verify_checksum=verify_checksum)
        attrs = {str(k): _jsonable(v) for k, v in f.attrs.items() if k != CHECKSUM_ATTR}
    _check_fields(where, fields)
    obs = fields["observations"]
    T = obs.shape[0]

    terminals = fields["terminals"] != 0
    has_timeouts = "timeouts" in fields
    if has_timeouts:
        timeouts = fields["timeouts"] != 0
    else:
        log.info("%s: no 'timeouts' field (older D4RL file); splitting at 'terminals' only", where)
        timeouts = np.zeros(T, dtype=bool)
    starts, lengths = split_episodes(terminals | timeouts)

    md = _file_metadata(where, attrs, fields, terminals, timeouts, has_timeouts)
    if verify_checksum:
        md["checksum_verified"] = True
    rewards = fields.get("rewards")
    return TrajectoryDataset(
        name=name or p.stem,
        observations=np.ascontiguousarray(obs, dtype=np.float32),
        rewards=None if rewards is None else np.ascontiguousarray(rewards, dtype=np.float32),
        starts=starts,
        lengths=lengths,
        success=None,
        kind="d4rl",
        source=where,
        metadata=md,
    )


def _hdf5_image(data: Mapping[str, np.ndarray], md: Mapping[str, Any], md_json: str, compression: str | None) -> memoryview:
    """The bytes of the whole HDF5 file, built in memory.

    Building in memory keeps HDF5 away from the disk: a full disk or a refused write then
    fails in one plain ``write`` call (HDF5 writing to a full disk raises from several
    places, also while objects are garbage-collected, and can crash the interpreter).
    """
    import h5py

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        for k, arr in data.items():
            comp = compression if arr.dtype != bool else None
            f.create_dataset(k, data=arr, compression=comp)
        f.attrs[METADATA_ATTR] = md_json
        f.attrs[CHECKSUM_ATTR] = json.dumps(checksum_record(data, md_json), sort_keys=True)
        for k, v in md.items():
            if k in (METADATA_ATTR, CHECKSUM_ATTR):
                continue
            if isinstance(v, (str, bool, int, float)) and not (isinstance(v, str) and len(v) > 4096):
                f.attrs[k] = v
    return buf.getbuffer()


def write_d4rl_hdf5(
    path: str | os.PathLike[str],
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray,
    qpos: np.ndarray | None = None,
    qvel: np.ndarray | None = None,
    next_observations: np.ndarray | None = None,
    metadata: Mapping[str, Any] | None = None,
    *,
    extra_fields: Mapping[str, np.ndarray] | None = None,
    compression: str | None = "gzip",
) -> Path:
    """Write a D4RL-schema HDF5 file atomically (temp file in the same folder + ``os.replace``)
    with a checksum of every dataset and of the metadata (attribute ``prefekf_checksums``).

    Args:
        path: destination file; parent folders are created.
        observations: ``[T, obs_dim]`` (stored float32).
        actions: ``[T, act_dim]`` or ``[T]`` (stored float32, 2-D).
        rewards: ``[T]`` (stored float32).
        terminals: ``[T]`` (stored bool).
        timeouts: ``[T]`` (stored bool).
        qpos, qvel: optional ``[T, nq]`` / ``[T, nv]`` simulator state *before* each
            step (stored float64 under ``infos/``).
        next_observations: optional ``[T, obs_dim]`` (stored float32).
        metadata: JSON-serialisable dict stored in the file attributes.
        extra_fields: more per-step ``[T, ...]`` arrays stored under their keys (e.g.
            ``"infos/epsilon"``); readers of the schema ignore them.
        compression: h5py compression filter for the datasets (None for none).

    Returns:
        The path written.

    Raises:
        DatasetError: inconsistent lengths/shapes or non-finite values (naming the field),
            or an OS error while writing (permission denied, disk full, the path is a
            folder; naming the file). No partial file is left behind.
    """
    p = Path(path)
    where = str(p)
    obs = np.asarray(observations, dtype=np.float32)
    if obs.ndim != 2 or obs.shape[0] == 0:
        raise DatasetError(f"{where}: field 'observations' must be 2-D [T, obs_dim] with T > 0, got {obs.shape}")
    T = obs.shape[0]
    acts = np.asarray(actions, dtype=np.float32)
    if acts.ndim == 1:
        acts = acts[:, None]
    data: dict[str, np.ndarray] = {
        "observations": obs,
        "actions": acts,
        "rewards": np.asarray(rewards, dtype=np.float32).reshape(-1),
        "terminals": np.asarray(terminals).astype(bool).reshape(-1),
        "timeouts": np.asarray(timeouts).astype(bool).reshape(-1),
    }
    if next_observations is not None:
        data["next_observations"] = np.asarray(next_observations, dtype=np.float32)
        if data["next_observations"].shape != obs.shape:
            raise DatasetError(
                f"{where}: field 'next_observations' has shape {data['next_observations'].shape}, expected {obs.shape}"
            )
    if qpos is not None:
        data["infos/qpos"] = np.asarray(qpos, dtype=np.float64)
    if qvel is not None:
        data["infos/qvel"] = np.asarray(qvel, dtype=np.float64)
    for k, v in (extra_fields or {}).items():
        if k in data:
            raise DatasetError(f"{where}: extra field '{k}' clashes with a schema field")
        data[k] = np.asarray(v)
    for k, arr in data.items():
        if arr.shape[0] != T:
            raise DatasetError(f"{where}: field '{k}' has {arr.shape[0]} rows, expected {T} (same as 'observations')")
        _check_finite(where, k, arr)

    md = dict(metadata or {})
    try:
        md_json = json.dumps(md, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"{where}: metadata is not JSON-serialisable ({exc})") from exc

    image = _hdf5_image(data, md, md_json, compression)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise DatasetError(f"{where}: cannot write the file ({os_reason(exc)})") from exc
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(image)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; make it an ordinary readable file
        os.replace(tmp, p)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError):
            raise DatasetError(f"{where}: cannot write the file ({os_reason(exc)})") from exc
        raise
    return p
