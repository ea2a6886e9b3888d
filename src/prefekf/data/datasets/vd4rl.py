"""V-D4RL image folders (Lu et al. 2023; the paper's appendix "Reward learning from pixel
data"): a folder of numbered HDF5 shards, or a folder of ``.npz`` episodes (V-D4RL's and
DreamerV2's format).

**HDF5 shards** (V-D4RL's ``84px`` folders): files ``0.hdf5``, ``1.hdf5``, …, ``10.hdf5``
read in *numeric* order and concatenated (an episode may continue into the next shard),
each holding ``observation [N, 3, H, W]`` uint8, ``action [N, A]``, ``reward [N]``,
``discount [N]`` and ``step_type [N]`` (0 first, 1 mid, 2 last step of an episode).

**npz episodes**: one episode a file (``*.npz``, sorted by name; DreamerV2 names end in
the episode's length), holding ``image [T, H, W, 3]`` uint8, ``action``, ``reward``,
``discount`` and optionally ``is_first``, ``is_last``, ``is_terminal``.

**From dm_env's alignment to the project's** (:class:`TrajectoryDataset`: row ``t`` holds
the state ``s_t``, the action ``a_t`` taken there and the reward ``r_t`` that action
earned, as in D4RL). Both formats store an episode dm_env-style: row 0 is the reset (its
action and reward are zeros) and ``reward[i]`` arrives *with* ``observation[i]``, earned by
``action[i]`` taken in ``observation[i − 1]``. An episode of ``n`` rows becomes ``n − 1``
steps::

    s_t = observation[t],  a_t = action[t + 1],  r_t = reward[t + 1]     t = 0 … n − 2

so the last observation, which no action leaves, is only step ``n − 2``'s successor and
is not a step of its own. The episode ends in a *terminal* when its last ``discount`` is 0
(``is_terminal`` when the file has it), otherwise in a *timeout* (the time limit). A
one-row episode has no step and is dropped; rows before the first ``step_type`` 0 form an
episode of their own (a folder cut mid-episode).

Frames stay on disk and are read in chunks (:class:`~prefekf.data.datasets.images.ShardedFrames`).
These folders carry no simulator state: the oracle uses the stored rewards and there is
no EPIC distance.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from .base import DatasetError
from .images import ImageDataset, Shard, ShardedFrames, frames_layout, npz_header

__all__ = ["is_vd4rl_hdf5_dir", "is_npz_episode_dir", "load_vd4rl_hdf5", "load_npz_episodes", "dm_env_episodes"]

_SHARD = re.compile(r"(\d+)\.hdf5")
_STEP_FIELDS = ("action", "reward", "discount", "step_type")


def _shards(p: Path) -> list[Path]:
    return sorted((f for f in p.iterdir() if f.is_file() and _SHARD.fullmatch(f.name)), key=lambda f: int(f.name.split(".")[0]))


def is_vd4rl_hdf5_dir(p: Path) -> bool:
    return p.is_dir() and bool(_shards(p))


def is_npz_episode_dir(p: Path) -> bool:
    return p.is_dir() and any(f.suffix == ".npz" for f in p.iterdir() if f.is_file())


def _vector(where: str, name: str, a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1 or a.shape[0] != n:
        raise DatasetError(f"{where}: field '{name}' has shape {a.shape}, expected ({n},) like the observations")
    if a.dtype.kind not in "biuf" or (a.dtype.kind == "f" and not np.all(np.isfinite(a))):
        raise DatasetError(f"{where}: field '{name}' must be finite numbers")
    return a


def dm_env_episodes(first: np.ndarray, last_terminal: np.ndarray | None, discount: np.ndarray, where: str
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Episodes of dm_env-aligned rows → the project's steps (module docstring).

    ``first`` bool ``[N]`` marks each episode's reset row. Returns ``(rows [T], starts [E],
    terminal [E])``: the folder rows that become steps (``s_t = observation[rows[t]]``; its
    action and reward are those of row ``rows[t] + 1``), each kept episode's first step,
    and whether it ended in a terminal."""
    n = first.shape[0]
    begins = np.flatnonzero(first)
    if begins.size == 0 or begins[0] != 0:
        begins = np.concatenate([[0], begins])
    ends = np.concatenate([begins[1:], [n]])
    rows, starts, terminal = [], [], []
    for b, e in zip(begins.tolist(), ends.tolist()):
        if e - b < 2:
            continue
        starts.append(sum(r.size for r in rows))
        rows.append(np.arange(b, e - 1, dtype=np.int64))
        terminal.append(bool(last_terminal[e - 1]) if last_terminal is not None else bool(discount[e - 1] == 0))
    if not rows:
        raise DatasetError(f"{where}: no episode has a step (every episode is a lone reset row)")
    return np.concatenate(rows), np.asarray(starts, np.int64), np.asarray(terminal, bool)


def _dataset(where: str, name: str, rows: np.ndarray, starts: np.ndarray, terminal: np.ndarray, reward: np.ndarray,
             frames: ShardedFrames, md: dict[str, Any], kind: str) -> ImageDataset:
    T = rows.size
    lengths = np.diff(np.concatenate([starts, [T]])).astype(np.int64)
    md = {**md, "format": kind, "path": where, "num_terminals": int(terminal.sum()), "num_timeouts": int((~terminal).sum()),
          "alignment": "dm_env rows converted to (s_t, a_t, r_t) steps (prefekf.data.datasets.vd4rl)"}
    return ImageDataset(name=name, observations=np.zeros((T, 0), np.float32), rewards=reward[rows + 1].astype(np.float32),
                        starts=starts, lengths=lengths, kind=kind, source=where, metadata=md, frames=frames)


def _read_shard(f: Path) -> tuple[dict[str, np.ndarray], tuple[int, ...], bool]:
    import h5py

    where = str(f)
    try:
        h = h5py.File(f, "r")
    except OSError as exc:
        raise DatasetError(f"{where}: not a readable HDF5 file ({exc})") from exc
    with h:
        for k in ("observation", *_STEP_FIELDS):
            if k not in h:
                raise DatasetError(f"{where}: missing field '{k}' (a V-D4RL shard holds observation, action, reward, "
                                   "discount, step_type)")
        obs = h["observation"]
        channels_first = frames_layout(obs.shape, obs.dtype, where, "observation")
        n = int(obs.shape[0])
        arrays = {k: np.asarray(h[k][()]) for k in _STEP_FIELDS}
    for k in ("reward", "discount", "step_type"):
        arrays[k] = _vector(where, k, arrays[k], n)
    if arrays["action"].ndim != 2 or arrays["action"].shape[0] != n:
        raise DatasetError(f"{where}: field 'action' has shape {arrays['action'].shape}, expected ({n}, action_dim)")
    bad = ~np.isin(arrays["step_type"], (0, 1, 2))
    if bad.any():
        raise DatasetError(f"{where}: field 'step_type' has value {arrays['step_type'][bad][0].item()!r} at row {int(np.argmax(bad))}; "
                           "expected 0 (first), 1 (mid) or 2 (last)")
    return arrays, tuple(obs.shape), channels_first


def load_vd4rl_hdf5(path: str | Path, *, name: str | None = None) -> ImageDataset:
    """A folder of V-D4RL HDF5 shards (module docstring)."""
    p = Path(path)
    where = str(p)
    parts, shards, hw = [], [], None
    for f in _shards(p):
        arrays, shape, channels_first = _read_shard(f)
        size = tuple(shape[2:]) if channels_first else tuple(shape[1:3])
        if hw is not None and size != hw:
            raise DatasetError(f"{f}: frames of {size[0]}x{size[1]} pixels, earlier shards have {hw[0]}x{hw[1]}")
        hw = size
        parts.append(arrays)
        shards.append((f, shape[0], channels_first))
    if not parts:
        raise DatasetError(f"{where}: no numbered .hdf5 shards (0.hdf5, 1.hdf5, …)")
    cat = {k: np.concatenate([a[k] for a in parts]) for k in _STEP_FIELDS}
    rows, starts, terminal = dm_env_episodes(cat["step_type"] == 0, None, cat["discount"], where)
    offsets = np.cumsum([0] + [n for _, n, _ in shards])
    frame_shards = []
    for (f, n, cf), off in zip(shards, offsets[:-1]):
        local = rows[(rows >= off) & (rows < off + n)] - off
        frame_shards.append(Shard(f, "observation", "hdf5", cf, local))
    md = {"num_shards": len(shards), "action_dim": int(cat["action"].shape[1]), "folder_rows": int(offsets[-1])}
    return _dataset(where, name or p.name, rows, starts, terminal, cat["reward"], ShardedFrames(frame_shards, hw), md,
                    "vd4rl_hdf5")


def _npz_episode(f: Path) -> tuple[dict[str, np.ndarray], tuple[int, ...]]:
    where = str(f)
    shape, dtype = npz_header(f, "image")
    if frames_layout(shape, dtype, where, "image"):
        raise DatasetError(f"{where}: field 'image' has shape {shape}; npz episodes store [T, H, W, 3]")
    try:
        with np.load(f) as z:
            keys = set(z.files)
            for k in ("action", "reward", "discount"):
                if k not in keys:
                    raise DatasetError(f"{where}: missing field '{k}'")
            arrays = {k: np.asarray(z[k]) for k in ("action", "reward", "discount", "is_first", "is_terminal") if k in keys}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{where}: not a readable .npz file ({exc})") from exc
    n = shape[0]
    for k in ("reward", "discount", "is_first", "is_terminal"):
        if k in arrays:
            arrays[k] = _vector(where, k, arrays[k], n)
    if arrays["action"].ndim != 2 or arrays["action"].shape[0] != n:
        raise DatasetError(f"{where}: field 'action' has shape {arrays['action'].shape}, expected ({n}, action_dim)")
    return arrays, shape


def load_npz_episodes(path: str | Path, *, name: str | None = None) -> ImageDataset:
    """A folder of ``.npz`` episodes (module docstring); each file is one episode."""
    p = Path(path)
    where = str(p)
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix == ".npz")
    if not files:
        raise DatasetError(f"{where}: no .npz episode files")
    rewards, discounts, firsts, terminals, shards, hw = [], [], [], [], [], None
    for f in files:
        arrays, shape = _npz_episode(f)
        if hw is not None and tuple(shape[1:3]) != hw:
            raise DatasetError(f"{f}: frames of {shape[1]}x{shape[2]} pixels, earlier episodes have {hw[0]}x{hw[1]}")
        hw, n = tuple(shape[1:3]), shape[0]
        first = np.zeros(n, bool)
        first[0] = True  # one file, one episode
        rewards.append(arrays["reward"])
        discounts.append(arrays["discount"])
        firsts.append(first)
        terminals.append(arrays["is_terminal"] != 0 if "is_terminal" in arrays else arrays["discount"] == 0)
        shards.append((f, n))
    rows, starts, terminal = dm_env_episodes(np.concatenate(firsts), np.concatenate(terminals), np.concatenate(discounts), where)
    offsets = np.cumsum([0] + [n for _, n in shards])
    frame_shards = [Shard(f, "image", "npz", False, rows[(rows >= off) & (rows < off + n)] - off)
                    for (f, n), off in zip(shards, offsets[:-1])]
    return _dataset(where, name or p.name, rows, starts, terminal, np.concatenate(rewards), ShardedFrames(frame_shards, hw),
                    {"num_episode_files": len(files)}, "vd4rl_npz")
