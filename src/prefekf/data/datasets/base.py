"""The one trajectory-dataset abstraction every reader produces.

Everything downstream (segment sampling, oracles, the loop) sees only this class, so
it is blind to whether the data came from a D4RL HDF5 file, a Minari dataset, a SOAR
folder, a generated MuJoCo dataset or the synthetic task.

Trajectories are stored concatenated: ``observations[starts[i] : starts[i] + lengths[i]]``
is trajectory ``i``. Only valid timesteps are stored (SOAR masks are applied by the
reader), so a trajectory is always a contiguous block.

A dataset may have no rewards (``rewards is None``): a user's own trajectories, to be
labelled by a person rather than by a synthetic oracle. Readers return such datasets only
when asked (``require_rewards=False``); return statistics are then null.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["TrajectoryDataset", "DatasetError", "read_json_object"]


class DatasetError(ValueError):
    """A dataset could not be read; the message names the file and the field."""


@dataclass(frozen=True, eq=False)
class TrajectoryDataset:
    """Trajectories of states with ground-truth per-step rewards.

    Attributes:
        name: short human-readable name (e.g. ``"halfcheetah-mixed"``).
        observations: float32 ``[T, obs_dim]``, all trajectories concatenated.
        rewards: float32 ``[T]`` ground-truth per-step reward (env reward; zeros for
            SOAR, whose preferences come from ``success`` instead), or None for a
            dataset without rewards.
        starts: int64 ``[N]`` index of the first step of each trajectory.
        lengths: int64 ``[N]`` number of valid steps of each trajectory (>= 1).
        success: bool ``[N]`` or None; per-trajectory success flag (SOAR).
        kind: ``"d4rl" | "minari" | "soar" | "generated" | "synthetic"``.
        source: where it came from (a path or ``"builtin:NAME"``).
        metadata: free-form JSON-serialisable information (env id, generator recipe,
            counts, ...).
    """

    name: str
    observations: np.ndarray
    rewards: np.ndarray | None
    starts: np.ndarray
    lengths: np.ndarray
    success: np.ndarray | None = None
    kind: str = "d4rl"
    source: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = self.source or self.name
        obs = self.observations
        if obs.ndim != 2:
            raise DatasetError(f"{where}: field 'observations' must be 2-D [T, obs_dim], got shape {obs.shape}")
        if obs.shape[0] == 0:
            raise DatasetError(f"{where}: field 'observations' is empty")
        if obs.shape[1] == 0:
            raise DatasetError(f"{where}: field 'observations' has shape {obs.shape}: no state features (obs_dim 0)")
        if self.rewards is not None and self.rewards.shape != (obs.shape[0],):
            raise DatasetError(
                f"{where}: field 'rewards' has shape {self.rewards.shape}, expected ({obs.shape[0]},)"
            )
        if not np.all(np.isfinite(obs)):
            bad = int(np.argwhere(~np.isfinite(obs))[0, 0])
            raise DatasetError(f"{where}: field 'observations' has a non-finite value at step {bad}")
        if self.rewards is not None and not np.all(np.isfinite(self.rewards)):
            bad = int(np.argwhere(~np.isfinite(self.rewards))[0, 0])
            raise DatasetError(f"{where}: field 'rewards' has a non-finite value at step {bad}")
        if self.starts.shape != self.lengths.shape or self.starts.ndim != 1 or self.starts.size == 0:
            raise DatasetError(f"{where}: no trajectories (fields 'starts'/'lengths' empty or mismatched)")
        if np.any(self.lengths < 1) or np.any(self.starts < 0) or np.any(self.starts + self.lengths > obs.shape[0]):
            raise DatasetError(f"{where}: trajectory bounds ('starts'/'lengths') fall outside 'observations'")
        if self.success is not None and self.success.shape != self.starts.shape:
            raise DatasetError(
                f"{where}: field 'success' has shape {self.success.shape}, expected {self.starts.shape}"
            )

    @property
    def num_trajectories(self) -> int:
        return int(self.starts.shape[0])

    @property
    def num_states(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[1])

    @property
    def has_rewards(self) -> bool:
        return self.rewards is not None

    def trajectory_returns(self) -> np.ndarray:
        """Ground-truth undiscounted return of each trajectory, float64 ``[N]``.

        Raises:
            DatasetError: the dataset has no rewards.
        """
        if self.rewards is None:
            raise DatasetError(f"{self.source or self.name}: no field 'rewards', so no trajectory returns")
        csum = np.concatenate([[0.0], np.cumsum(self.rewards, dtype=np.float64)])
        return csum[self.starts + self.lengths] - csum[self.starts]

    def summary(self) -> dict[str, Any]:
        """Counts and return statistics (``return_*`` are None without rewards); JSON-ready."""
        rets = self.trajectory_returns() if self.rewards is not None else None
        out = {
            "name": self.name,
            "kind": self.kind,
            "source": self.source,
            "num_trajectories": self.num_trajectories,
            "num_states": self.num_states,
            "obs_dim": self.obs_dim,
            "has_rewards": self.rewards is not None,
            "return_min": None if rets is None else float(rets.min()),
            "return_mean": None if rets is None else float(rets.mean()),
            "return_max": None if rets is None else float(rets.max()),
            "length_min": int(self.lengths.min()),
            "length_max": int(self.lengths.max()),
        }
        if self.success is not None:
            out["num_success"] = int(self.success.sum())
            out["num_failure"] = int((~self.success).sum())
        return out


def read_json_object(path: Path, what: str = "metadata") -> dict[str, Any]:
    """A JSON file holding an object; DatasetError naming the file otherwise."""
    import json

    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: cannot be read as JSON ({exc})") from exc
    if not isinstance(obj, dict):
        raise DatasetError(f"{path}: expected a JSON object of {what}, got a JSON {type(obj).__name__}")
    return obj
