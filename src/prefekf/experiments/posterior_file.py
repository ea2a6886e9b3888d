"""``posterior.npz``: a run's final posterior state and feature normaliser, written by
:func:`posterior_arrays` and read back, checked, by :func:`read_posterior`.

Layout: ``state_0 … state_{n-1}`` (the method state's leaves in ``jax.tree`` order),
``normalizer_mean`` / ``normalizer_std`` ``[obs_dim]`` (and ``normalizer_clip``), and
``meta_json`` (``obs_dim`` — the reward model's input size —, ``warmup``, ``max_len``,
``capacity``, ``num_leaves``, and ``features``, the input features of
:mod:`prefekf.data.features`; a file without it, from before they existed, used the
observation itself).

Reading checks everything a later computation would trip over, and names the file and
the array in one line: the meta fields against the run's ``config.json`` (warm-up size,
capacity = warm-up + budget, segment length), every leaf's shape and dtype against the
state layout the method's ``init`` gives for these sizes (:func:`jax.eval_shape`, no
computation), and that every floating array is finite — a damaged or hand-edited file
is refused instead of turning into NaN rewards or an XLA shape error downstream.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..learning.config import ConfigError, RunConfig
from ..learning.loop import build_method
from ..maths.reward_model import LabelledPairs, RewardMLP
from ..posteriors import PosteriorMethod
from ..data.features import FEATURES, MAZE_OBS_DIM as _MAZE_OBS_DIM, feature_dim
from ..data.pairs import Normalizer
from .rundir import RunDirError, load_arrays

__all__ = ["posterior_arrays", "state_layout", "read_posterior"]

_META_INTS = ("obs_dim", "warmup", "max_len", "capacity", "num_leaves")


def posterior_arrays(state: Any, model: RewardMLP, task: Any, capacity: int) -> dict[str, np.ndarray]:
    """The arrays of ``posterior.npz`` (module docstring)."""
    leaves = jax.tree.leaves(state)
    arrays = {f"state_{i}": np.asarray(x) for i, x in enumerate(leaves)}
    arrays["normalizer_mean"] = task.normalizer.mean
    arrays["normalizer_std"] = task.normalizer.std
    if task.normalizer.clip is not None:
        arrays["normalizer_clip"] = np.asarray(task.normalizer.clip, np.float64)
    meta = {"obs_dim": model.obs_dim, "warmup": task.warmup.size, "max_len": task.max_len, "capacity": capacity, "num_leaves": len(leaves),
            "features": task.normalizer.features}
    arrays["meta_json"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    return arrays


def state_layout(method: PosteriorMethod, obs_dim: int, warmup: int, max_len: int, capacity: int) -> Any:
    """The method state's structure for these sizes: a pytree of ``ShapeDtypeStruct``."""
    n, L, D = warmup, max_len, obs_dim
    f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)  # noqa: E731
    warm = LabelledPairs(f32(n, L, D), f32(n, L), f32(n, L, D), f32(n, L), f32(n), f32(n))
    return jax.eval_shape(lambda k, w: method.init(k, w, capacity), jax.random.key(0), warm)


def _meta(arrays: dict[str, np.ndarray], where: Path) -> dict[str, Any]:
    try:
        meta = json.loads(bytes(arrays["meta_json"]).decode())
    except KeyError:
        raise RunDirError(f"{where}: missing array 'meta_json'") from None
    except (ValueError, UnicodeDecodeError, TypeError) as e:
        raise RunDirError(f"{where}: array 'meta_json' is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise RunDirError(f"{where}: array 'meta_json' must hold a JSON object")
    for k in _META_INTS:
        v = meta.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if k in ("obs_dim", "max_len") else 0):
            raise RunDirError(f"{where}: meta_json field {k!r} is {v!r}; expected a non-negative integer")
    out: dict[str, Any] = {k: int(meta[k]) for k in _META_INTS}
    out["features"] = meta.get("features", "observation")
    return out


def _check_meta(meta: dict[str, int], config: RunConfig, config_json: dict[str, Any], where: Path) -> None:
    """The sizes in ``meta_json`` against what ``config.json`` says the run used."""
    resolved = config_json.get("resolved") if isinstance(config_json.get("resolved"), dict) else {}
    expected = {"warmup": config.task.warmup, "capacity": meta["warmup"] + config.budget, "max_len": resolved.get("segment_length")}
    for k, v in expected.items():
        if v is not None and meta[k] != v:
            raise RunDirError(f"{where}: meta_json field {k!r} is {meta[k]}; the run's config.json gives {v}")


def _finite(name: str, a: np.ndarray, where: Path) -> None:
    if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise RunDirError(f"{where}: array {name!r} holds {bad} non-finite value(s) (NaN or inf); the posterior is damaged — "
                          "rerun the run with --overwrite")


def _features(meta: dict[str, Any], where: Path) -> str:
    features = meta["features"]
    if not isinstance(features, str) or features not in FEATURES or features == "auto":
        raise RunDirError(f"{where}: meta_json field 'features' is {features!r}; expected observation or goal-relative")
    if features == "goal-relative" and meta["obs_dim"] != feature_dim(features, _MAZE_OBS_DIM):
        raise RunDirError(f"{where}: meta_json field 'features' is 'goal-relative', which makes "
                          f"{feature_dim(features, _MAZE_OBS_DIM)} inputs, but field 'obs_dim' is {meta['obs_dim']}")
    return features


def _normalizer(arrays: dict[str, np.ndarray], obs_dim: int, features: str, where: Path) -> Normalizer:
    for name in ("normalizer_mean", "normalizer_std"):
        if name not in arrays:
            raise RunDirError(f"{where}: missing array {name!r}")
        a = arrays[name]
        if a.shape != (obs_dim,):
            raise RunDirError(f"{where}: array {name!r} has shape {a.shape}; the run's observations need ({obs_dim},)")
        _finite(name, a, where)
    if np.any(arrays["normalizer_std"] <= 0):
        raise RunDirError(f"{where}: array 'normalizer_std' must be positive")
    clip = None
    if "normalizer_clip" in arrays:
        c = arrays["normalizer_clip"]
        if c.shape != () or not np.isfinite(c) or float(c) <= 0:
            raise RunDirError(f"{where}: array 'normalizer_clip' must be one positive number")
        clip = float(c)
    return Normalizer(arrays["normalizer_mean"], arrays["normalizer_std"], clip, features)


def _leaves(arrays: dict[str, np.ndarray], layout: Any, meta: dict[str, int], method: str, version: Any, where: Path) -> list[np.ndarray]:
    expected = jax.tree.leaves(layout)
    if meta["num_leaves"] != len(expected):
        raise RunDirError(f"{where}: holds {meta['num_leaves']} arrays, method {method!r} needs {len(expected)} "
                          f"(run directory format version {version}, written by an older prefekf?)")
    leaves = []
    for i, spec in enumerate(expected):
        name = f"state_{i}"
        if name not in arrays:
            raise RunDirError(f"{where}: missing array {name!r} (method {method!r} has {len(expected)})")
        a = arrays[name]
        if a.shape != tuple(spec.shape) or a.dtype != np.dtype(spec.dtype):
            raise RunDirError(f"{where}: array {name!r} is {a.dtype}{list(a.shape)}; the {method} posterior of this run "
                              f"(config.json) is {np.dtype(spec.dtype)}{list(spec.shape)}")
        _finite(name, a, where)
        leaves.append(a)
    return leaves


def read_posterior(path: Path, config: RunConfig, config_json: dict[str, Any],
                   version: Any) -> tuple[RewardMLP, PosteriorMethod, Any, Normalizer]:
    """``(model, method, state, normalizer)`` from ``path``, checked (module docstring);
    RunDirError naming the file and the array otherwise."""
    arrays = load_arrays(path)
    meta = _meta(arrays, path)
    _check_meta(meta, config, config_json, path)
    normalizer = _normalizer(arrays, meta["obs_dim"], _features(meta, path), path)
    try:
        model, method = build_method(config, meta["obs_dim"], meta["max_len"])
    except ConfigError as e:
        raise RunDirError(f"{path}: the sizes in meta_json do not fit the run's config.json ({e})") from None
    layout = state_layout(method, meta["obs_dim"], meta["warmup"], meta["max_len"], meta["capacity"])
    leaves = _leaves(arrays, layout, meta, config.method.name, version, path)
    state = jax.tree.unflatten(jax.tree.structure(layout), [jnp.asarray(x) for x in leaves])
    return model, method, state, normalizer
