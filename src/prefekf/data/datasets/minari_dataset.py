"""Read a local Minari dataset directory.

Minari (0.5) stores a dataset as ``<root>/<namespace>/<name>-v<k>/data/`` holding
``metadata.json`` and ``main_data.hdf5`` (HDF5 format; the Arrow format stores episode
folders instead). Each episode ``episode_N`` has ``observations`` with ``T + 1`` rows
(the final observation after the last step), and ``actions``, ``rewards``,
``terminations``, ``truncations`` with ``T`` rows.

:func:`load_minari` opens the folder through ``minari.MinariDataset(<dir>/data)``, which
reads a local path directly (no ``MINARI_DATASETS_PATH``, no network) and handles both
storage formats. If the ``minari`` package is not installed (it is the optional extra
``prefekf[minari]``), or cannot open the folder, the HDF5 file is read directly with
h5py; only Arrow-format datasets need the package. Either way the final observation of
each episode is dropped so that ``observations[t]`` is the state in which ``rewards[t]``
was received. Dict / tuple observations are flattened per step into one float vector:
dict keys in sorted order (recursively), tuple entries in index order, each entry
reshaped to ``[T, -1]``. Episodes without ``rewards`` are accepted with
``require_rewards=False`` (the dataset's rewards are then None).
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from ...common.extras import require
from .base import DatasetError, TrajectoryDataset, read_json_object

__all__ = ["load_minari", "is_minari_dir"]

log = logging.getLogger(__name__)


def _data_dir(path: Path) -> Path | None:
    """The ``data/`` folder of a Minari dataset, given the dataset folder or ``data/`` itself."""
    for d in (path / "data", path):
        if (d / "metadata.json").is_file() and (
            (d / "main_data.hdf5").is_file() or any(c.is_dir() for c in d.iterdir())
        ):
            return d
    return None


def is_minari_dir(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a local Minari dataset folder (or its ``data/`` subfolder)."""
    p = Path(path)
    try:
        return p.is_dir() and _data_dir(p) is not None
    except OSError:
        return False


def _flatten_obs(obs: Any, where: str, key: str = "observations") -> np.ndarray:
    """Flatten a (possibly nested dict/tuple) observation batch to float32 ``[T+1, D]``."""
    if isinstance(obs, dict):
        if not obs:
            raise DatasetError(f"{where}: field '{key}' is an empty dict")
        parts = [_flatten_obs(obs[k], where, f"{key}/{k}") for k in sorted(obs)]
    elif isinstance(obs, (list, tuple)):
        parts = [_flatten_obs(v, where, f"{key}/{i}") for i, v in enumerate(obs)]
    else:
        arr = np.asarray(obs)
        if arr.dtype.kind not in "biuf":
            raise DatasetError(f"{where}: field '{key}' has non-numeric dtype {arr.dtype}")
        if arr.ndim == 0:
            raise DatasetError(f"{where}: field '{key}' is a scalar, expected one row per step")
        return arr.reshape(arr.shape[0], int(np.prod(arr.shape[1:]))).astype(np.float32)
    n = {p.shape[0] for p in parts}
    if len(n) != 1:
        raise DatasetError(f"{where}: field '{key}' has sub-fields with different numbers of rows {sorted(n)}")
    return np.concatenate(parts, axis=1)


def _episodes_via_minari(data_dir: Path) -> list[dict[str, Any]]:
    # MissingExtraError (an ImportError) when minari is absent: the caller falls back to h5py
    minari = require("minari", "minari", "reading Arrow-format Minari datasets")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = minari.MinariDataset(str(data_dir))
        out = []
        for ep in ds.iterate_episodes():
            out.append(
                {
                    "id": int(ep.id),
                    "observations": ep.observations,
                    "rewards": np.asarray(ep.rewards),
                    "terminations": np.asarray(ep.terminations),
                    "truncations": np.asarray(ep.truncations),
                }
            )
    return out


def _read_group(g: Any) -> Any:
    import h5py

    if isinstance(g, h5py.Dataset):
        return np.asarray(g[()])
    return {k: _read_group(g[k]) for k in g.keys()}


def _episodes_via_hdf5(data_dir: Path, *, require_rewards: bool = True, no_minari: str = "") -> list[dict[str, Any]]:
    import h5py

    f_path = data_dir / "main_data.hdf5"
    where = str(f_path)
    if not f_path.is_file():
        hint = f"; {no_minari}" if no_minari else ""
        raise DatasetError(f"{where}: no such file (only HDF5-format Minari datasets can be read without minari){hint}")
    try:
        f = h5py.File(f_path, "r")
    except OSError as exc:
        raise DatasetError(f"{where}: not a readable HDF5 file ({exc})") from exc
    out = []
    with f:
        names = [k for k in f.keys() if k.startswith("episode_")]
        try:
            names.sort(key=lambda k: int(k.split("_", 1)[1]))
        except ValueError as exc:
            raise DatasetError(f"{where}: unexpected episode group name ({exc})") from exc
        for k in names:
            g = f[k]
            ep: dict[str, Any] = {"id": int(k.split("_", 1)[1])}
            for field in ("observations", "rewards", "terminations", "truncations"):
                if field == "rewards" and field not in g and not require_rewards:
                    ep[field] = None
                    continue
                if field not in g:
                    hint = " (a dataset without rewards needs require_rewards=False)" if field == "rewards" else ""
                    raise DatasetError(f"{where}: episode '{k}' is missing field '{field}'{hint}")
                ep[field] = _read_group(g[field])
            out.append(ep)
    return out


def _read_episodes(data_dir: Path, where: str, require_rewards: bool) -> tuple[list[dict[str, Any]], str]:
    """Episodes through the minari package if it can read them, else with h5py; and which reader."""
    if not require_rewards and _hdf5_without_rewards(data_dir):  # minari itself cannot read these
        return _episodes_via_hdf5(data_dir, require_rewards=False), "h5py"
    try:
        return _episodes_via_minari(data_dir), "minari"
    except ImportError as exc:
        log.info("%s: %s; reading main_data.hdf5 with h5py", where, exc)
        return _episodes_via_hdf5(data_dir, require_rewards=require_rewards, no_minari=str(exc)), "h5py"
    except DatasetError:
        raise
    except Exception as exc:  # noqa: BLE001 - minari raises assorted errors on bad data
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())
        log.warning("%s: minari could not open the dataset (%s); reading the HDF5 file directly", where, reason)
        return _episodes_via_hdf5(data_dir, require_rewards=require_rewards), "h5py"


def _hdf5_without_rewards(data_dir: Path) -> bool:
    """True if ``main_data.hdf5`` exists and its first episode has no ``rewards``."""
    import h5py

    try:
        with h5py.File(data_dir / "main_data.hdf5", "r") as f:
            first = next((f[k] for k in f.keys() if k.startswith("episode_")), None)
            return first is not None and "rewards" not in first
    except (OSError, TypeError):
        return False


def _numeric(value: Any, tag: str, field: str) -> np.ndarray:
    """``value`` as a flat float64 array ``[T]``, or a DatasetError naming the field."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"{tag}: field '{field}' has non-numeric dtype {arr.dtype}")
    return arr.astype(np.float64).reshape(-1)


def _check_episode(ep: dict[str, Any], tag: str) -> tuple[np.ndarray, np.ndarray | None, int]:
    """``(observations [T, D] float32, rewards [T] float64 or None, T)`` of one episode.

    ``T`` is the number of steps (rows of ``rewards``, or of ``terminations`` when the
    episode has no rewards); ``observations`` holds ``T + 1`` rows in the file.
    """
    flags = {f: _numeric(ep[f], tag, f) for f in ("terminations", "truncations")}
    rew = None if ep["rewards"] is None else _numeric(ep["rewards"], tag, "rewards")
    ref = "rewards" if rew is not None else "terminations"
    T = (rew if rew is not None else flags["terminations"]).shape[0]
    obs = _flatten_obs(ep["observations"], tag)
    if obs.shape[0] != T + 1:
        raise DatasetError(f"{tag}: field 'observations' has {obs.shape[0]} rows, expected {T + 1} (len('{ref}') + 1)")
    if obs.shape[1] == 0:
        raise DatasetError(f"{tag}: field 'observations' has shape {obs.shape}: no state features (obs_dim 0)")
    for fld, a in flags.items():
        if a.shape[0] != T:
            raise DatasetError(f"{tag}: field '{fld}' has {a.shape[0]} rows, expected {T} (same as '{ref}')")
    if not np.all(np.isfinite(obs[:T])):
        bad = int(np.argwhere(~np.isfinite(obs[:T]))[0, 0])
        raise DatasetError(f"{tag}: field 'observations' has a non-finite value (NaN/inf) at step {bad}")
    if rew is not None and not np.all(np.isfinite(rew)):
        bad = int(np.argwhere(~np.isfinite(rew))[0, 0])
        raise DatasetError(f"{tag}: field 'rewards' has a non-finite value (NaN/inf) at step {bad}")
    return obs[:T], rew, T


def _env_id(meta: dict[str, Any]) -> Any:
    try:
        spec = json.loads(meta["env_spec"]) if isinstance(meta.get("env_spec"), str) else None
    except ValueError:
        return None
    return spec.get("id") if isinstance(spec, dict) else None


def load_minari(
    path: str | os.PathLike[str], *, name: str | None = None, require_rewards: bool = True
) -> TrajectoryDataset:
    """Load a local Minari dataset folder.

    Args:
        path: the dataset folder (holding ``data/metadata.json`` and
            ``data/main_data.hdf5``), or its ``data/`` subfolder.
        name: dataset name; defaults to the Minari ``dataset_id`` (or the folder name).
        require_rewards: when False, episodes without a ``rewards`` field are accepted
            (all of them or none) and the dataset's ``rewards`` are None.

    Returns:
        A :class:`TrajectoryDataset` with ``kind="minari"``: one trajectory per episode
        with at least one step, observations float32 ``[T, obs_dim]`` (the final
        observation of each episode dropped; dict observations flattened in sorted key
        order), rewards float32 ``[T]`` or None. ``metadata`` has ``dataset_id``,
        ``env_id``, ``algorithm_name``, ``minari_version``, ``total_episodes``,
        ``total_steps``, ``num_terminated``, ``num_truncated``, ``reader`` ("minari" or
        "h5py") and, for dict observations, ``observation_keys`` (the flattening order).

    Raises:
        DatasetError: not a Minari folder, ``metadata.json`` not a JSON object,
            unreadable data, inconsistent or non-numeric episode fields; one line naming
            the file, the episode and the field.
    """
    p = Path(path)
    where = str(p)
    if not p.exists():
        raise DatasetError(f"{where}: no such directory")
    data_dir = _data_dir(p) if p.is_dir() else None
    if data_dir is None:
        raise DatasetError(f"{where}: not a Minari dataset folder (expected data/metadata.json and data/main_data.hdf5)")
    meta = read_json_object(data_dir / "metadata.json", "dataset metadata")
    episodes, reader = _read_episodes(data_dir, where, require_rewards)

    data_file = data_dir / "main_data.hdf5"
    ewhere = str(data_file if data_file.exists() else data_dir)
    obs_parts, rew_parts, lengths = [], [], []
    n_term = n_trunc = n_empty = 0
    obs_keys: list[str] | None = None
    for ep in episodes:
        tag = f"{ewhere}: episode {ep['id']}"
        if isinstance(ep["observations"], dict) and obs_keys is None:
            obs_keys = _key_order(ep["observations"])
        obs, rew, T = _check_episode(ep, tag)
        if (rew is None) != (episodes[0]["rewards"] is None):
            raise DatasetError(f"{tag}: field 'rewards' is present in some episodes but not in others")
        if T == 0:
            n_empty += 1
            continue
        if obs_parts and obs.shape[1] != obs_parts[0].shape[1]:
            raise DatasetError(
                f"{tag}: field 'observations' has dimension {obs.shape[1]}, other episodes have {obs_parts[0].shape[1]}"
            )
        n_term += int(np.any(ep["terminations"]))
        n_trunc += int(np.any(ep["truncations"]))
        obs_parts.append(obs)
        rew_parts.append(rew)
        lengths.append(T)
    if not lengths:
        raise DatasetError(f"{ewhere}: no episodes with at least one step")

    lengths_a = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]]).astype(np.int64)
    md: dict[str, Any] = {
        "format": "minari",
        "path": str(p),
        "reader": reader,
        "dataset_id": meta.get("dataset_id"),
        "env_id": _env_id(meta),
        "algorithm_name": meta.get("algorithm_name"),
        "minari_version": meta.get("minari_version"),
        "data_format": meta.get("data_format"),
        "total_episodes": meta.get("total_episodes", len(episodes)),
        "total_steps": meta.get("total_steps", int(lengths_a.sum())),
        "num_terminated": n_term,
        "num_truncated": n_trunc,
        "num_empty_episodes_dropped": n_empty,
    }
    if obs_keys is not None:
        md["observation_keys"] = obs_keys
    has_rewards = rew_parts[0] is not None
    if not has_rewards:
        md["has_rewards"] = False
    ds_name = name or meta.get("dataset_id") or (p.name if p.name != "data" else p.parent.name)
    return TrajectoryDataset(
        name=str(ds_name),
        observations=np.concatenate(obs_parts, axis=0),
        rewards=np.concatenate(rew_parts).astype(np.float32) if has_rewards else None,
        starts=starts,
        lengths=lengths_a,
        success=None,
        kind="minari",
        source=str(p),
        metadata=md,
    )


def _key_order(obs: Any, prefix: str = "") -> list[str]:
    """The flattening order of a dict/tuple observation as ``a/b`` paths."""
    if isinstance(obs, dict):
        return [k2 for k in sorted(obs) for k2 in _key_order(obs[k], f"{prefix}{k}/")]
    if isinstance(obs, (list, tuple)):
        return [k2 for i, v in enumerate(obs) for k2 in _key_order(v, f"{prefix}{i}/")]
    return [prefix.rstrip("/")]
