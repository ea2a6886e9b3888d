"""Offline-RL transitions ``(s, a, r, s', done)`` from a D4RL-schema HDF5 file.

The file format is the one of :mod:`prefekf.data.datasets.d4rl_hdf5` (the built-in MuJoCo
datasets are such files in the cache). Semantics follow D4RL's ``qlearning_dataset``:

* ``terminals`` is the bootstrapping mask: a terminal step's target is ``r`` alone
  (the agent fell; there is no future).
* ``timeouts`` only cut an episode (the time limit); the target still bootstraps from
  ``V(s')``, because the state itself is not absorbing.
* ``next_observations`` is used when present. Without it, ``s'`` of step ``t`` is
  ``s_{t+1}`` of the same episode; the last step of an episode has no successor, so it
  is kept only when it is terminal (its ``s'`` is never used: ``done = 1``; ``s`` is
  stored as a placeholder) and dropped otherwise (a timeout or an unfinished trailing
  episode), as D4RL does.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..data.datasets.base import DatasetError
from ..data.datasets.d4rl_hdf5 import METADATA_ATTR, load_d4rl_hdf5, split_episodes

__all__ = [
    "Transitions",
    "TransitionsError",
    "load_transitions",
    "read_file_attrs",
    "transitions_from_arrays",
]


class TransitionsError(DatasetError):
    """A transitions file is unusable for offline RL; the message names the file and field."""


class Transitions(NamedTuple):
    """Transitions, one row per usable environment step (``N`` rows).

    Fields:
        obs:       float32 ``[N, obs_dim]`` state ``s_t``.
        actions:   float32 ``[N, act_dim]`` action ``a_t``.
        rewards:   float32 ``[N]`` reward ``r_t`` as stored in the file.
        next_obs:  float32 ``[N, obs_dim]`` successor ``s_{t+1}``.
        dones:     float32 ``[N]`` 1.0 at terminal steps (no bootstrapping), else 0.0.
        timeouts:  bool ``[N]`` the episode was cut after this step (bootstrapping kept).
        episodes:  int32 ``[N]`` index of the episode each row belongs to.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray
    episodes: np.ndarray

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.actions.shape[1])


def transitions_from_arrays(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    terminals: np.ndarray,
    timeouts: np.ndarray | None = None,
    next_observations: np.ndarray | None = None,
    *,
    where: str = "arrays",
) -> Transitions:
    """Build :class:`Transitions` from per-step arrays in D4RL layout.

    Args:
        observations: ``[T, obs_dim]``; actions ``[T, act_dim]`` or ``[T]``;
            rewards, terminals, timeouts ``[T]``; next_observations ``[T, obs_dim]`` or None.
        where: name used in error messages (the file).

    Returns:
        The transitions; rows without a successor are dropped (see the module docstring).
    """
    obs = np.asarray(observations, dtype=np.float32)
    T = obs.shape[0]
    acts = np.asarray(actions, dtype=np.float32)
    if acts.ndim == 1:
        acts = acts[:, None]
    if acts.ndim != 2 or acts.shape[0] != T:
        raise TransitionsError(f"{where}: field 'actions' has shape {acts.shape}, expected ({T}, act_dim)")
    rew = np.asarray(rewards, dtype=np.float32).reshape(-1)
    term = np.asarray(terminals).reshape(-1) != 0
    tout = np.zeros(T, dtype=bool) if timeouts is None else np.asarray(timeouts).reshape(-1) != 0
    for name, arr in (("rewards", rew), ("terminals", term), ("timeouts", tout)):
        if arr.shape[0] != T:
            raise TransitionsError(f"{where}: field '{name}' has {arr.shape[0]} rows, expected {T}")
    starts, lengths = split_episodes(term | tout)
    episodes = np.repeat(np.arange(starts.size, dtype=np.int32), lengths)
    if next_observations is not None:
        nxt = np.asarray(next_observations, dtype=np.float32)
        if nxt.shape != obs.shape:
            raise TransitionsError(f"{where}: field 'next_observations' has shape {nxt.shape}, expected {obs.shape}")
        keep = np.ones(T, dtype=bool)
    else:
        nxt = np.empty_like(obs)
        nxt[:-1] = obs[1:]
        last = starts + lengths - 1
        nxt[last] = obs[last]  # placeholder; only kept where done = 1, so never bootstrapped
        keep = np.ones(T, dtype=bool)
        keep[last] = term[last]
    if not keep.any():
        raise TransitionsError(f"{where}: no usable transitions (no 'next_observations' and every episode has one step)")
    return Transitions(
        obs=np.ascontiguousarray(obs[keep]),
        actions=np.ascontiguousarray(acts[keep]),
        rewards=np.ascontiguousarray(rew[keep]),
        next_obs=np.ascontiguousarray(nxt[keep]),
        dones=term[keep].astype(np.float32),
        timeouts=tout[keep],
        episodes=episodes[keep],
    )


def read_file_attrs(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The HDF5 root attributes of ``path`` as plain Python, with the JSON metadata that
    :func:`prefekf.data.datasets.write_d4rl_hdf5` stores merged in (file attributes win)."""
    import h5py

    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        raw = dict(f.attrs.items())
    if METADATA_ATTR in raw:
        try:
            md = json.loads(raw[METADATA_ATTR])
            if isinstance(md, dict):
                out.update(md)
        except (TypeError, ValueError):
            pass
    for k, v in raw.items():
        if k == METADATA_ATTR:
            continue
        if isinstance(v, bytes):
            v = v.decode("utf-8", errors="replace")
        elif isinstance(v, np.generic):
            v = v.item()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        out[str(k)] = v
    return out


def load_transitions(path: str | os.PathLike[str]) -> Transitions:
    """Load the transitions of a D4RL-schema HDF5 file.

    Args:
        path: the ``.hdf5`` file (e.g. ``prefekf.data.datasets.generate_builtin(name)``).

    Returns:
        :class:`Transitions` with the file's rewards (ground truth for the built-in
        tasks; a relabelled file's learned rewards otherwise).

    Raises:
        TransitionsError / DatasetError: missing file, a missing or malformed field
            (``actions``, ``terminals``, ...), non-finite values; the message names the
            file and the field.
    """
    import h5py

    p = Path(path)
    where = str(p)
    load_d4rl_hdf5(p)  # validates the schema (required fields, lengths, finiteness) with one-line errors
    with h5py.File(p, "r") as f:
        fields = {k: np.asarray(f[k][()]) for k in ("observations", "actions", "rewards", "terminals")}
        for k in ("timeouts", "next_observations"):
            fields[k] = np.asarray(f[k][()]) if k in f else None
    acts = fields["actions"]
    if acts.ndim not in (1, 2) or acts.size == 0:
        raise TransitionsError(f"{where}: field 'actions' has shape {acts.shape}, expected [T, act_dim]")
    return transitions_from_arrays(
        fields["observations"],
        acts,
        fields["rewards"],
        fields["terminals"],
        fields["timeouts"],
        fields["next_observations"],
        where=where,
    )
