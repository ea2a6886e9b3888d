"""Small synthetic image data for the pixel tests: frames drawn here (never rendered), and
writers of each on-disk image format (V-D4RL HDF5 shards, npz episodes, D4RL-schema HDF5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prefekf.data.datasets.images import ArrayFrames, ImageDataset


def moving_square(n_traj: int = 12, length: int = 40, size: int = 32, seed: int = 0):
    """Frames of a bright square moving right at a per-trajectory speed on a dark floor;
    the reward of a step is the square's speed there (visible only across frames)."""
    rng = np.random.default_rng(seed)
    frames, rewards = [], []
    for _ in range(n_traj):
        speed = rng.uniform(0.0, 2.0)
        x = rng.uniform(0, size - 6)
        for t in range(length):
            v = speed * (1.0 + 0.5 * np.sin(0.3 * t))
            f = np.full((size, size, 3), 20, np.uint8)
            xi = int(x) % (size - 6)
            f[12:18, xi:xi + 6] = (250, 200, 40)
            f[:, :, 2] += np.uint8(t % 7)  # a little texture so that frames differ
            frames.append(f)
            rewards.append(v)
            x += v
    starts = np.arange(n_traj, dtype=np.int64) * length
    return np.stack(frames), np.asarray(rewards, np.float32), starts, np.full(n_traj, length, np.int64)


def image_dataset(n_traj: int = 12, length: int = 40, size: int = 32, seed: int = 0, with_state: bool = False) -> ImageDataset:
    frames, rewards, starts, lengths = moving_square(n_traj, length, size, seed)
    T = frames.shape[0]
    obs = np.stack([rewards, np.cos(np.arange(T))], 1).astype(np.float32) if with_state else np.zeros((T, 0), np.float32)
    return ImageDataset(name="squares", observations=obs, rewards=rewards, starts=starts, lengths=lengths, kind="test-images",
                        source="test:squares", frames=ArrayFrames(frames))


def dm_env_rows(frames: np.ndarray, rewards: np.ndarray, starts: np.ndarray, lengths: np.ndarray, act_dim: int = 2):
    """The dm_env layout of episodes: a reset row (zero action, zero reward) first, then
    ``reward[i]`` arriving with ``observation[i]``; episode e's steps become rows 1.. of it."""
    obs, act, rew, disc, st = [], [], [], [], []
    for s, n in zip(starts, lengths):
        for i in range(n + 1):  # n steps need n + 1 observations; the last repeats the final frame
            obs.append(frames[s + min(i, n - 1)])
            act.append(np.zeros(act_dim, np.float32) if i == 0 else np.full(act_dim, 0.1 * i, np.float32))
            rew.append(0.0 if i == 0 else rewards[s + i - 1])
            disc.append(1.0)
            st.append(0 if i == 0 else (2 if i == n else 1))
    return np.stack(obs), np.stack(act), np.asarray(rew, np.float32), np.asarray(disc, np.float32), np.asarray(st, np.uint8)


def write_vd4rl_shards(folder: Path, n_shards: int = 3, **kw) -> tuple[Path, np.ndarray]:
    """Numbered shards split at arbitrary rows (an episode continues into the next shard);
    returns the folder and the true per-step rewards."""
    import h5py

    frames, rewards, starts, lengths = moving_square(**kw)
    obs, act, rew, disc, st = dm_env_rows(frames, rewards, starts, lengths)
    folder.mkdir(parents=True, exist_ok=True)
    cuts = np.linspace(0, obs.shape[0], n_shards + 1).astype(int)
    cuts[1:-1] += 7
    for i in range(n_shards):
        lo, hi = cuts[i], cuts[i + 1]
        # names 0, 1, ..., 10 sort wrongly as text: the test uses 0, 2, 10
        name = {0: "0", 1: "2", 2: "10"}.get(i, str(i * 10))
        with h5py.File(folder / f"{name}.hdf5", "w") as f:
            f["observation"] = np.moveaxis(obs[lo:hi], -1, 1)
            f["action"], f["reward"], f["discount"], f["step_type"] = act[lo:hi], rew[lo:hi], disc[lo:hi], st[lo:hi]
    return folder, rewards


def write_npz_episodes(folder: Path, **kw) -> tuple[Path, np.ndarray]:
    frames, rewards, starts, lengths = moving_square(**kw)
    folder.mkdir(parents=True, exist_ok=True)
    for e, (s, n) in enumerate(zip(starts, lengths)):
        obs, act, rew, disc, st = dm_env_rows(frames[s:s + n], rewards[s:s + n], np.array([0]), np.array([n]))
        np.savez(folder / f"20260101T0000{e:02d}-ep{e}-{obs.shape[0]}.npz", image=obs, action=act, reward=rew, discount=disc,
                 is_first=st == 0, is_last=st == 2, is_terminal=np.zeros(obs.shape[0], bool))
    return folder, rewards


def write_image_hdf5(path: Path, channels_first: bool = False, **kw) -> tuple[Path, np.ndarray]:
    import h5py

    frames, rewards, starts, lengths = moving_square(**kw)
    T = frames.shape[0]
    timeouts = np.zeros(T, bool)
    timeouts[starts + lengths - 1] = True
    with h5py.File(path, "w") as f:
        f["observations"] = np.moveaxis(frames, -1, 1) if channels_first else frames
        f["actions"] = np.zeros((T, 2), np.float32)
        f["rewards"], f["terminals"], f["timeouts"] = rewards, np.zeros(T, bool), timeouts
    return path, rewards


def write_fake_pixel_task(cache_dir: Path, name: str = "halfcheetah-mixed-pixels", seed: int = 0, **kw) -> Path:
    """A tiny stand-in for a built-in pixel task, written where the cache keeps the real
    one (never rendered): the D4RL schema with a state twin (2-D state vectors) as
    ``observations``, the synthetic frames as ``infos/pixels`` and checksums, so
    ``load_dataset(name)`` reads it as the cached task. No ``env_id``: no EPIC, no IQL
    evaluation."""
    from prefekf.data.datasets import write_d4rl_hdf5
    from prefekf.data.datasets.mujoco_pixels import PIXELS_FIELD, pixel_cached_path

    ds = image_dataset(with_state=True, **kw)
    T = ds.num_states
    frames = ds.frames.read(np.arange(T))
    ends = ds.starts + ds.lengths - 1
    timeouts = np.zeros(T, bool)
    timeouts[ends] = True
    nxt = np.concatenate([ds.observations[1:], ds.observations[-1:]])
    path = pixel_cached_path(name, seed=seed, cache_dir=cache_dir)
    md = {"name": name, "kind": "generated-pixels", "seed": int(seed), "description": "test stand-in"}
    return write_d4rl_hdf5(path, ds.observations, np.zeros((T, 2), np.float32), ds.rewards, np.zeros(T, bool), timeouts,
                           next_observations=nxt, metadata=md, extra_fields={PIXELS_FIELD: frames})
