"""Independent cross-check of prefekf's IQL with d3rlpy's, in a separate venv.

d3rlpy is PyTorch and pins gymnasium 1.0.0, so it is not a dependency; this script does
not import prefekf (nor ``common.py``, which needs JAX). It trains d3rlpy's IQL on a prefekf-generated D4RL-schema file with the
paper's settings (Adam 3e-4, batch 256, γ 0.99, τ 0.005, expectile 0.7, temperature 3.0,
exp-advantage clip 100, 2×256 MLPs, twin Q, cosine decay of every learning rate as
prefekf's default ``lr_decay="all"``), on the same reward transform (z-score over the
dataset's transitions, clipped to ±10; the file has no terminals, so no absorbing-state
floor is involved — see ``prefekf.offline_rl.reward_transform``), and evaluates the
deterministic policy in the file's gymnasium environment, normalised with the reference
scores in the side file prefekf wrote (``<file>.refscores.json``).

Setup (once; the CPU torch wheel, never a CUDA build):

    python3 -m venv /tmp/d3venv && . /tmp/d3venv/bin/activate
    pip install "torch==2.13.0+cpu" d3rlpy==2.8.1 "gymnasium[mujoco]==1.0.0" h5py
    OMP_NUM_THREADS=1 python benchmarks/crosscheck_d3rlpy.py DATASET.hdf5 --reward gt --steps 20000 --seed 0

Prints one JSON line per evaluation; ``--out FILE`` writes them all.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def transformed_rewards(rewards: np.ndarray, kind: str) -> np.ndarray:
    """prefekf's transform: clip((r − μ) / σ, −10, 10); all zeros for the Zero reference."""
    if kind == "zero":
        return np.zeros_like(rewards, dtype=np.float32)
    mu, sd = float(rewards.mean()), float(rewards.std())
    return np.clip((rewards - mu) / sd, -10.0, 10.0).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--reward", choices=["gt", "zero"], default="gt")
    ap.add_argument("--steps", type=int, default=20_000)
    ap.add_argument("--eval-every", type=int, default=5_000)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out")
    a = ap.parse_args()

    import d3rlpy
    import gymnasium as gym
    import h5py
    from d3rlpy.logging import NoopAdapterFactory
    from d3rlpy.models.encoders import VectorEncoderFactory
    from d3rlpy.optimizers import AdamFactory, CosineAnnealingLRFactory

    path = Path(a.dataset)
    with h5py.File(path, "r") as f:
        obs, act = np.asarray(f["observations"], np.float32), np.asarray(f["actions"], np.float32)
        rew, term, tout = np.asarray(f["rewards"], np.float64), np.asarray(f["terminals"], bool), np.asarray(f["timeouts"], bool)
        env_id, max_steps = str(f.attrs["env_id"]), int(f.attrs["max_episode_steps"])
    if term.any():
        raise SystemExit(f"{path}: has terminal states; this cross-check covers files without them (absorbing floor not modelled)")
    refs = json.loads(path.with_suffix(".refscores.json").read_text())
    lo, hi = refs["ref_min_score"], refs["ref_max_score"]
    tout[-1] = True  # the last trajectory ends where the file ends
    dataset = d3rlpy.dataset.MDPDataset(obs, act, transformed_rewards(rew, a.reward), term, tout)

    d3rlpy.seed(a.seed)
    enc = VectorEncoderFactory(hidden_units=[256, 256])
    opt = lambda: AdamFactory(lr_scheduler_factory=CosineAnnealingLRFactory(T_max=a.steps))  # noqa: E731
    iql = d3rlpy.algos.IQLConfig(actor_learning_rate=3e-4, critic_learning_rate=3e-4, batch_size=256, gamma=0.99, tau=0.005,
                                 n_critics=2, expectile=0.7, weight_temp=3.0, max_weight=100.0, actor_encoder_factory=enc,
                                 critic_encoder_factory=enc, value_encoder_factory=enc, actor_optim_factory=opt(),
                                 critic_optim_factory=opt()).create(device="cpu:0")
    env = gym.make(env_id, max_episode_steps=max_steps)
    rows, t0 = [], time.perf_counter()
    for epoch, _ in iql.fitter(dataset, n_steps=a.steps, n_steps_per_epoch=a.eval_every, show_progress=False,
                                 save_interval=10**9, logger_adapter=NoopAdapterFactory()):
        returns = []
        for ep in range(a.episodes):
            o, _ = env.reset(seed=10_000 * a.seed + 100 * epoch + ep)
            done, total = False, 0.0
            while not done:
                o, r, terminated, truncated, _ = env.step(iql.predict(np.asarray(o, np.float32)[None])[0])
                total += float(r)
                done = terminated or truncated
            returns.append(total)
        mean = float(np.mean(returns))
        row = {"step": epoch * a.eval_every, "return_mean": mean, "return_std": float(np.std(returns)),
               "normalized_score": 100.0 * (mean - lo) / (hi - lo), "reward": a.reward, "seed": a.seed,
               "elapsed_s": time.perf_counter() - t0, "d3rlpy": d3rlpy.__version__, "env_id": env_id}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if a.out:
        Path(a.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
