"""A reward-learning run's reward, as a function of raw observations.

:func:`load_reward` loads a complete run directory (:func:`prefekf.load_run`), draws the
posterior's ``M`` models once, and returns :class:`LearnedReward`: a callable
``obs [T, obs_dim] → (mean [T], std [T])`` of the per-state reward ``r_θ(s)`` over the
``M`` models, with the run's own feature normalisation (fitted on its training states)
applied inside. The per-state mean is what relabelling and offline RL use
(:mod:`.relabel`); the std is the posterior's disagreement. Used on the run's own dataset,
:meth:`LearnedReward.check_dataset` tells whether that dataset is still the one the run
learned from (its recorded fingerprint). A run on image data (the conv model) gives the
reward of frames instead: ``frames uint8 [T, H, W, 3] → (mean [T], std [T])`` per frame
(:attr:`LearnedReward.takes_frames`; docs/pixels.md).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..data.features import observation_dim
from ..learning.config import ConfigError
from ..experiments import load_run
from ..experiments.fingerprint import check_fingerprint, recorded_fingerprint
from ..experiments.rundir import REWARD_KIND, RunDirError, run_kind

__all__ = ["LearnedReward", "RewardSourceError", "load_reward"]


class RewardSourceError(ConfigError):
    """A reward source cannot be used (unknown, or its observation size does not match the
    dataset); the message names the source and the sizes."""


class LearnedReward:
    """The learned reward of one run (see the module docstring).

    Attributes:
        run_dir: the run directory; obs_dim: observation size the reward takes;
        num_models: ``M``; config: the run's config as a dict; method: its method name;
        summary: its ``summary.json``.
    """

    def __init__(self, run_dir: Path, fn: Any, obs_dim: int, num_models: int, config: dict[str, Any], method: str,
                 summary: dict[str, Any], frames: Any = None) -> None:
        self.run_dir, self._fn, self.obs_dim, self.num_models = run_dir, fn, obs_dim, num_models
        self.config, self.method, self.summary = config, method, summary
        self.frames = frames  # image runs: the reward of frames (prefekf.experiments.image_runs.FrameReward)

    @property
    def takes_frames(self) -> bool:
        """Whether the run learned from frames: the reward then takes ``uint8 [T, H, W, 3]``
        frames of consecutive steps (``episode_starts`` marks where episodes begin)."""
        return self.frames is not None

    def __call__(self, observations: np.ndarray, episode_starts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        if self.frames is not None:
            try:
                return self.frames(np.asarray(observations), episode_starts)
            except ValueError as e:
                raise RewardSourceError(f"{self.run_dir}: {e}") from None
        obs = np.asarray(observations)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim:
            raise RewardSourceError(f"{self.run_dir}: the run's reward takes observations of size {self.obs_dim}, "
                                    f"got shape {tuple(obs.shape)}")
        return self._fn(obs)

    @property
    def dataset_fingerprint(self) -> str | None:
        """The fingerprint of the dataset the run learned from (``summary.json``; None for
        runs written before it was recorded)."""
        return recorded_fingerprint(self.summary)

    def check_dataset(self, dataset: Any, *, where: str) -> None:
        """Refuse (:class:`~prefekf.experiments.fingerprint.FingerprintError`, one line
        naming ``where`` and both fingerprints) a ``dataset`` that is meant to be the run's
        own but is not the data it learned from — e.g. its file was relabelled in place."""
        check_fingerprint(self.dataset_fingerprint, dataset, where=where, run=str(self.run_dir))

    def mean(self, observations: np.ndarray) -> np.ndarray:
        """Only the posterior-mean reward ``[T]``."""
        return self(observations)[0]

    def __repr__(self) -> str:
        return f"LearnedReward({str(self.run_dir)!r}, method={self.method!r}, M={self.num_models}, obs_dim={self.obs_dim})"


def load_reward(run_dir: str | os.PathLike[str], *, num_models: int | None = None, key: jax.Array | None = None) -> LearnedReward:
    """The learned reward of a complete run directory.

    Args:
        run_dir: a directory written by ``prefekf run`` (or a sweep).
        num_models: ``M`` (default: the run's ``num_samples``).
        key: PRNG key of the posterior draws (default: fixed per run seed, so the same
            directory always gives the same function).

    Returns:
        :class:`LearnedReward`: ``obs [T, obs_dim] → (mean [T], std [T])``.

    Raises:
        RunDirError: not a complete run directory (an offline-RL run directory, a
            running or failed run); the message names the path.
    """
    p = Path(run_dir).expanduser()
    kind = run_kind(p)
    if kind is not None and kind != REWARD_KIND:
        raise RunDirError(f"{p}: a {kind} run directory, not a reward-learning run (prefekf run)")
    run = load_run(p)
    frames = run.frame_reward(key=key, n=num_models) if run.frame_reward is not None else None
    fn = run.reward_function(key=key, n=num_models) if frames is None else None
    # the reward takes raw observations; the model's inputs may add derived features (a
    # maze's goal-relative columns, docs/architecture.md), computed inside the normaliser
    obs_dim = observation_dim(run.normalizer.features, int(run.model.obs_dim))
    return LearnedReward(p, fn, obs_dim, int(num_models or run.method.num_samples), run.config.to_dict(),
                         run.config.method.name, run.summary, frames)
