"""Relabelling a dataset with a learned reward (``prefekf label``), and resolving the
dataset and reward source of an offline-RL run.

:func:`relabel` gives every transition ``t`` of a D4RL-schema dataset the learned reward

    r'_t = clip((r̄(s_t) − μ) / σ, −10, 10),   r̄(s) = 1/M Σ_m r_θm(s),

the posterior mean of the run's ``M`` models (:func:`.load_reward`, with the run's own
feature normalisation) passed through the one transform of :mod:`.reward_transform`
(``μ``, ``σ`` over the dataset's transitions), and writes it in the D4RL schema
(:func:`prefekf.data.datasets.write_d4rl_hdf5`) with the dataset's actions, terminals,
timeouts, next observations and ``infos/*`` (``qpos``, ``qvel``, ...) copied, the raw
``r̄`` and the models' std as ``infos/learned_reward_mean`` / ``infos/learned_reward_std``,
and the provenance in the file's attributes: the run's config, method and acquisition,
the prefekf git commit when known, the date, the transform, ``env_id`` and
``ref_min_score`` / ``ref_max_score`` (:func:`.reference_scores` of the source, so
normalised scores work on the new file too). A reward learned from camera frames (a run
on a built-in pixel task) relabels the task's state twin: each step gets the reward of its
frame stack, and the file keeps the state vectors, not the frames (:func:`frame_rewards`).
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..data.datasets import DatasetError, builtin_cached, detect_kind, generate_builtin, load_d4rl_hdf5, load_dataset, write_d4rl_hdf5
from .learned_reward import LearnedReward, RewardSourceError, load_reward
from .reference_scores import ENV_ID_ATTR, REF_MAX_ATTR, REF_MIN_ATTR, reference_scores
from .reward_transform import REWARD_CLIP, RewardTransform, transform_rewards
from .transitions import TransitionsError, read_file_attrs

__all__ = ["TRANSFORM_NAME", "frame_rewards", "git_commit", "learned_rewards", "read_d4rl_arrays", "relabel", "resolve_dataset"]

TRANSFORM_NAME = "zscore_clip"
_COPIED = ("actions", "terminals", "timeouts", "next_observations")


def resolve_dataset(name_or_path: str | os.PathLike[str], *, seed: int = 0, flag: str = "--dataset") -> Path:
    """The D4RL-schema file of a built-in task (generated / exported once into the cache,
    :func:`prefekf.data.datasets.generate_builtin`) or of a path.

    Raises:
        DatasetError: unknown name or missing path; a Minari or SOAR folder (offline RL
            needs one D4RL-schema file; the message names the flag).
    """
    kind = detect_kind(str(name_or_path))
    if kind == "builtin":
        return generate_builtin(str(name_or_path), seed=seed)
    if kind != "d4rl":
        raise DatasetError(f"{flag} {name_or_path}: a {kind} dataset; offline RL and relabelling need a D4RL-schema "
                           ".hdf5 file or a built-in task name")
    return Path(name_or_path).expanduser()


def read_d4rl_arrays(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every field of a D4RL-schema file (validated by the reader; ``rewards`` may be
    absent), keyed by its HDF5 path.

    Raises:
        TransitionsError: no ``actions`` (offline RL needs them); DatasetError: any
            schema error, naming the file and field.
    """
    import h5py

    where = str(path)
    with h5py.File(path, "r") as f:
        has_actions = "actions" in f
    if not has_actions:
        raise TransitionsError(f"{where}: missing field 'actions' (relabelling and offline RL need the actions)")
    load_d4rl_hdf5(path, require_rewards=False)
    out: dict[str, np.ndarray] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, np.asarray(obj[()])) if isinstance(obj, h5py.Dataset) else None)
    return out


def git_commit() -> str | None:
    """The git commit of this prefekf source tree, or None (an installed package)."""
    try:
        res = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return res.stdout.strip() or None if res.returncode == 0 else None


def learned_rewards(reward: LearnedReward, observations: np.ndarray, *, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                                                 RewardTransform]:
    """``(r' [T], r̄ [T], std [T], transform)`` of a learned reward on ``observations``.

    Raises:
        RewardSourceError: the observation sizes differ (naming both).
    """
    obs = np.asarray(observations)
    if obs.ndim != 2 or obs.shape[1] != reward.obs_dim:
        raise RewardSourceError(f"{reward.run_dir}: the run's reward takes observations of size {reward.obs_dim}, "
                                f"{where} has observations of size {obs.shape[1] if obs.ndim == 2 else obs.shape}")
    mean, std = reward(obs)
    r, t = transform_rewards(mean)
    return r, mean, std, t


def frame_rewards(reward: LearnedReward, name: str, seed: int, num_steps: int, *, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(mean [T], std [T])`` of a reward learned from frames on every step of the image
    dataset ``name`` whose state twin is being relabelled (the built-in pixel tasks: the
    frames and the state vectors of the same steps, docs/pixels.md).

    Raises:
        RewardSourceError: the dataset has no frames, or not one per step relabelled.
    """
    ds = load_dataset(name, seed=seed)
    if getattr(ds, "frames", None) is None:
        raise RewardSourceError(f"{reward.run_dir}: the run's reward takes camera frames; {where} has none (relabel a built-in "
                                "pixel task, whose state twin gets the frames' rewards)")
    if ds.num_states != num_steps:
        raise RewardSourceError(f"{reward.run_dir}: {where} has {ds.num_states} frames for {num_steps} steps")
    return reward.frames.of_dataset(ds)


def _transform_record(t: RewardTransform) -> dict[str, Any]:
    return {"name": TRANSFORM_NAME, "formula": "clip((r - mean) / std, -clip, clip)", "mean": t.mean, "std": t.std,
            "clip": t.clip, "floor": t.floor, "doc": "prefekf.offline_rl.reward_transform"}


def _same_file(a: Path, b: Path) -> bool:
    """Whether ``a`` and ``b`` name one file (``samefile`` where both exist, else the resolved paths)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.expanduser().resolve() == b.expanduser().resolve()


def _is_relabelled(path: Path) -> bool:
    """Whether ``path`` is a file an earlier ``prefekf label`` wrote (its attributes say so)."""
    try:
        attrs = read_file_attrs(path)
    except Exception:  # not HDF5, unreadable: not ours
        return False
    return attrs.get("kind") == "relabelled" and attrs.get("prefekf_command") == "prefekf label"


def _check_out(out: Path, run_dir: Path, overwrite: bool) -> None:
    """Refuse a directory, a file inside the run directory, or an existing file without
    ``overwrite`` (checks that need no data)."""
    if out.is_dir():
        raise DatasetError(f"{out}: is a directory; choose another --out")
    run = run_dir.expanduser().resolve()
    if run in out.expanduser().resolve().parents:
        raise DatasetError(f"{out}: inside the run directory {run_dir}; write the relabelled file elsewhere")
    if out.exists() and not overwrite:
        raise DatasetError(f"{out}: exists; choose another --out or pass --overwrite")


def _check_not_a_source(out: Path, sources: list[tuple[str, Path | None]]) -> None:
    """Refuse ``out`` when it is one of the datasets read (the one relabelled, the run's
    own), and an existing ``out`` that an earlier ``prefekf label`` did not write."""
    for what, src in sources:
        if src is not None and _same_file(out, src):
            raise DatasetError(f"{out}: is {what}; relabelling writes a new file — choose another --out")
    if out.exists() and not _is_relabelled(out):
        raise DatasetError(f"{out}: exists and was not written by `prefekf label`; --overwrite replaces only an earlier "
                           "relabelled file — choose another --out")


def _run_dataset_path(name: str, seed: int) -> Path | None:
    """The file of the run's own dataset, where there is one without generating anything."""
    try:
        kind = detect_kind(name)
        if kind == "builtin" and builtin_cached(name, seed=seed) is False:
            return None
        return resolve_dataset(name, seed=seed) if kind in ("builtin", "d4rl") else None
    except DatasetError:
        return None


def _check_own_dataset(reward: LearnedReward, name: str, seed: int, src: Path) -> None:
    """The run's own dataset must be the one it learned from: its fingerprint as recorded
    in ``summary.json`` (:mod:`prefekf.experiments.fingerprint`)."""
    if reward.dataset_fingerprint is not None:
        reward.check_dataset(load_dataset(name, seed=seed, require_rewards=False), where=f"dataset {src}")


def _metadata(run_dir: Path, reward: LearnedReward, name: str, src: Path, t: RewardTransform, refs: Any,
              attrs: dict[str, Any]) -> dict[str, Any]:
    md = {
        "name": f"{Path(src).stem}-relabelled",
        "kind": "relabelled",
        "source_dataset": name,
        "source_path": str(src),
        "reward_run": str(Path(run_dir).expanduser().resolve()),
        "run_config": reward.config,
        "method": reward.method,
        "acquisition": reward.config.get("acquisition", {}).get("name"),
        "num_models": reward.num_models,
        "reward": "posterior mean over the run's models of the per-state reward r(s_t), then the transform",
        "reward_transform": _transform_record(t),
        "reward_clip": REWARD_CLIP,
        "reward_floor": t.floor,
        "git_commit": git_commit(),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "prefekf_command": "prefekf label",
    }
    if attrs.get(ENV_ID_ATTR):
        md[ENV_ID_ATTR] = str(attrs[ENV_ID_ATTR])
    for key in ("max_episode_steps",):
        if key in attrs:
            md[key] = attrs[key]
    if refs is not None:
        md[REF_MIN_ATTR], md[REF_MAX_ATTR] = refs.r_random, refs.r_best
    return md


def relabel(run_dir: str | os.PathLike[str], out: str | os.PathLike[str], *, dataset: str | os.PathLike[str] | None = None,
            overwrite: bool = False) -> Path:
    """Write ``out``: ``dataset`` (default: the run's own ``task.dataset``) with the run's
    learned reward (module docstring). Returns the path written.

    ``out`` is never one of the datasets read (the one relabelled, the run's own) nor a
    file inside the run directory; ``overwrite`` replaces only a file an earlier
    ``prefekf label`` wrote. Relabelling the run's own dataset checks that it is still
    the data the run learned from (the fingerprint in ``summary.json``).

    Raises:
        RunDirError: ``run_dir`` is not a complete reward-learning run, or its posterior is damaged.
        RewardSourceError: the dataset's observation size differs from the run's.
        TransitionsError / DatasetError: no ``actions``, a schema error, a refused ``out``
            (see above), the run's own dataset changed since the run, or ``out`` cannot be written.
    """
    out, run_path = Path(out).expanduser(), Path(run_dir).expanduser()
    _check_out(out, run_path, overwrite)
    reward = load_reward(run_path)
    task = reward.config.get("task", {})
    own_name, own_seed = str(task.get("dataset")), int(task.get("dataset_seed", 0))
    name = str(dataset) if dataset is not None else own_name
    src = resolve_dataset(name, seed=own_seed if dataset is None else 0)
    own_src = src if dataset is None else _run_dataset_path(own_name, own_seed)
    _check_not_a_source(out, [("the dataset being relabelled", src), ("the run's input dataset", own_src)])
    if own_src is not None and _same_file(src, own_src):
        _check_own_dataset(reward, own_name, own_seed, src)
    arrays = read_d4rl_arrays(src)
    obs = arrays["observations"]
    if reward.takes_frames:  # a reward of frames relabels the state twin (the frames stay out of the new file)
        mean, std = frame_rewards(reward, name, own_seed if dataset is None else 0, obs.shape[0], where=f"dataset {name}")
        r, t = transform_rewards(mean)
    else:
        r, mean, std, t = learned_rewards(reward, obs, where=f"dataset {name}")
    infos = {k: v for k, v in arrays.items() if k.startswith("infos/") and k not in ("infos/qpos", "infos/qvel", "infos/pixels")}
    infos.update({"infos/learned_reward_mean": mean, "infos/learned_reward_std": std})
    md = _metadata(run_path, reward, name, src, t, reference_scores(src), read_file_attrs(src))
    return write_d4rl_hdf5(out, obs, arrays["actions"], r, arrays["terminals"],
                           arrays.get("timeouts", np.zeros(obs.shape[0], bool)), qpos=arrays.get("infos/qpos"),
                           qvel=arrays.get("infos/qvel"), next_observations=arrays.get("next_observations"), metadata=md,
                           extra_fields=infos)
