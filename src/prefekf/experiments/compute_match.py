"""The "same compute budget" variant (paper appendix "Training runtime under the same compute
budget"): cut the baselines' gradient steps per
update until one update costs what a PreferenceEKF update costs *on this machine*.

    t_ekf      = median wall time of one jitted EKF update (same task, model, seed)
    t_fixed    = median time of the baseline's update with ``update_steps = 0``
                 (buffer write, Laplace's GGN + Cholesky, LLMCMC's NUTS, ...)
    t_step     = (t(update_steps = k) − t_fixed) / k           per gradient step
    steps      = max(1, round((t_ekf − t_fixed) / t_step))

A baseline whose fixed part alone exceeds the EKF update (Laplace's Cholesky, LLMCMC's
NUTS) gets the minimum of one gradient step per label. The result depends on the machine
(and its load), so it is recorded in the run's ``config.json``
(``method.options.update_steps``) and ``summary.json`` (``same_compute``); rerun with ``--option update_steps=K`` to reproduce a run exactly.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from ..learning.config import RunConfig
from ..learning.loop import build_method
from ..learning.task import Task

__all__ = ["matched_update_steps"]


def _median_time(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def matched_update_steps(config: RunConfig, task: Task, *, probe_steps: int = 40, repeats: int = 7) -> dict[str, Any]:
    """Gradient steps per update for ``config.method`` that match the EKF's update time.

    Returns ``{"update_steps", "ekf_update_s", "fixed_s", "step_s"}``. Raises ValueError for
    a method without gradient steps (``ekf``).
    """
    if config.method.name == "ekf":
        raise ValueError("same_compute applies to the baselines; the EKF is the reference")
    key = jax.random.key(config.seed)
    capacity = task.warmup.size + max(config.budget, 1)
    warm, one = task.warmup_pairs(), task.pool_pair(0)
    obs_dim = int(task.states.shape[1])

    def update_time(cfg: RunConfig) -> float:
        _, method = build_method(cfg, obs_dim, task.max_len)
        state = jax.jit(lambda k, w: method.init(k, w, capacity))(key, warm)
        return _median_time(jax.jit(method.update), (key, state, one), repeats)

    ekf_cfg = config.replace(method="ekf", num_samples=None, method_options={})
    t_ekf = update_time(ekf_cfg)
    opts = {k: v for k, v in config.method.options.items() if k != "update_steps"}
    t0 = update_time(config.replace(method_options={**opts, "update_steps": 0}))
    tk = update_time(config.replace(method_options={**opts, "update_steps": probe_steps}))
    t_step = max((tk - t0) / probe_steps, 1e-9)
    steps = max(1, int(round((t_ekf - t0) / t_step)))
    return {"update_steps": steps, "ekf_update_s": t_ekf, "fixed_s": t0, "step_s": t_step}
