"""Image data readers: V-D4RL HDF5 shard folders, npz episode folders, D4RL-schema HDF5
with image observations, the built-in pixel tasks' subset (no rendering here), and every
refusal in one line."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from pixel_kit import image_dataset, moving_square, write_image_hdf5, write_npz_episodes, write_vd4rl_shards

from prefekf.data.datasets import DatasetError, detect_kind, load_dataset
from prefekf.data.datasets.images import ArrayFrames, ImageDataset, frame_stack_rows
from prefekf.data.datasets.mujoco_pixels import PIXEL_TASKS, _subset, select_windows
from prefekf.data.datasets.vd4rl import dm_env_episodes


def _expected(kw=None):
    frames, rewards, starts, lengths = moving_square(**(kw or {}))
    return frames, rewards, starts, lengths


def test_vd4rl_shards_numeric_order_episodes_across_shards_and_dm_env_alignment(tmp_path):
    folder, _ = write_vd4rl_shards(tmp_path / "84px")
    assert detect_kind(folder) == "vd4rl_hdf5"
    ds = load_dataset(folder)
    frames, rewards, starts, lengths = _expected()
    # each dm_env episode of n + 1 rows (reset first) is n project steps: s_t = obs[t], r_t = reward[t + 1]
    np.testing.assert_array_equal(ds.lengths, lengths)
    np.testing.assert_array_equal(ds.starts, starts)
    np.testing.assert_allclose(ds.rewards, rewards)
    np.testing.assert_array_equal(ds.frames.read(np.arange(ds.num_states)), frames)
    rows = np.array([5, 0, 479, 200, 201])
    np.testing.assert_array_equal(ds.frames.read(rows), frames[rows])
    assert ds.obs_dim == 0 and not ds.has_state and ds.metadata["num_timeouts"] == ds.num_trajectories


def test_dm_env_episodes_terminal_from_discount_and_lone_reset_dropped():
    first = np.array([1, 0, 0, 1, 1, 0], bool)
    discount = np.array([1, 1, 0, 1, 1, 1], np.float32)
    rows, starts, terminal = dm_env_episodes(first, None, discount, "x")
    np.testing.assert_array_equal(rows, [0, 1, 4])  # the lone reset row 3 has no step
    np.testing.assert_array_equal(starts, [0, 2])
    np.testing.assert_array_equal(terminal, [True, False])


def test_npz_episode_folder(tmp_path):
    folder, _ = write_npz_episodes(tmp_path / "npz", n_traj=4, length=10, size=16)
    assert detect_kind(folder) == "vd4rl_npz"
    ds = load_dataset(folder)
    frames, rewards, starts, lengths = _expected(dict(n_traj=4, length=10, size=16))
    np.testing.assert_array_equal(ds.lengths, lengths)
    np.testing.assert_allclose(ds.rewards, rewards)
    np.testing.assert_array_equal(ds.frames.read(np.array([0, 9, 10, 39])), frames[[0, 9, 10, 39]])


@pytest.mark.parametrize("channels_first", [False, True])
def test_d4rl_schema_file_with_image_observations(tmp_path, channels_first):
    path, _ = write_image_hdf5(tmp_path / "img.hdf5", channels_first=channels_first, n_traj=3, length=8, size=16)
    assert detect_kind(path) == "image_hdf5"
    ds = load_dataset(path)
    frames, rewards, starts, lengths = _expected(dict(n_traj=3, length=8, size=16))
    np.testing.assert_array_equal(ds.lengths, lengths)
    np.testing.assert_array_equal(ds.frames.read(np.array([3, 20, 0])), frames[[3, 20, 0]])


def _shard(path, **over):
    n = 6
    arrays = {"observation": np.zeros((n, 3, 8, 8), np.uint8), "action": np.zeros((n, 2), np.float32),
              "reward": np.zeros(n, np.float32), "discount": np.ones(n, np.float32),
              "step_type": np.array([0, 1, 1, 1, 1, 2], np.uint8)}
    arrays.update(over)
    path.mkdir(exist_ok=True)
    with h5py.File(path / "0.hdf5", "w") as f:
        for k, v in arrays.items():
            if v is not None:
                f[k] = v
    return path


@pytest.mark.parametrize("over, needle", [
    ({"observation": np.zeros((6, 3, 8, 8), np.float32)}, "must be uint8"),
    ({"observation": np.zeros((6, 8, 8), np.uint8)}, "images must be"),
    ({"observation": np.zeros((6, 4, 8, 8), np.uint8)}, "3 colour channels"),
    ({"reward": np.zeros(5, np.float32)}, "field 'reward' has shape"),
    ({"action": np.zeros((5, 2), np.float32)}, r"field 'action' has shape \(5, 2\), expected \(6, action_dim\)"),
    ({"step_type": np.array([0, 1, 3, 1, 1, 2], np.uint8)}, "field 'step_type' has value 3"),
    ({"discount": None}, "missing field 'discount'"),
])
def test_vd4rl_shard_refusals_are_one_line(tmp_path, over, needle):
    folder = _shard(tmp_path / "bad", **over)
    with pytest.raises(DatasetError, match=needle) as e:
        load_dataset(folder)
    assert "\n" not in str(e.value) and str(folder) in str(e.value)
    assert str(folder / "0.hdf5") in str(e.value)  # the shard itself


def test_npz_and_image_hdf5_refusals(tmp_path):
    (tmp_path / "npz").mkdir()
    np.savez(tmp_path / "npz" / "ep-3.npz", image=np.zeros((3, 8, 8, 3), np.float32), action=np.zeros((3, 1)),
             reward=np.zeros(3), discount=np.ones(3))
    with pytest.raises(DatasetError, match="must be uint8"):
        load_dataset(tmp_path / "npz")
    with h5py.File(tmp_path / "f.hdf5", "w") as f:
        f["observations"] = np.zeros((4, 8, 8, 3), np.int16)
        f["actions"], f["rewards"], f["terminals"] = np.zeros((4, 1)), np.zeros(4), np.zeros(4, bool)
    with pytest.raises(DatasetError, match="must be uint8"):
        load_dataset(tmp_path / "f.hdf5")


def test_run_on_a_bad_image_file_exits_2_with_one_line(tmp_path):
    from testkit import cli, one_line_error

    with h5py.File(tmp_path / "float.hdf5", "w") as f:
        f["observations"] = np.zeros((4, 8, 8, 3), np.float32)  # pixels must be uint8
        f["actions"], f["rewards"], f["terminals"] = np.zeros((4, 1)), np.zeros(4), np.zeros(4, bool)
    res = cli(["run", "--dataset", tmp_path / "float.hdf5", "--quiet", "--out", tmp_path / "r1"])
    one_line_error(res, "must be uint8")
    text = res.output.replace("\n", "")  # rich folds a long path over lines
    assert "float.hdf5" in text and "observations" in text
    folder = _shard(tmp_path / "shards", observation=np.zeros((6, 3, 8, 8), np.int16))
    res = cli(["run", "--dataset", folder, "--quiet", "--out", tmp_path / "r2"])
    one_line_error(res, "must be uint8")
    assert "0.hdf5" in res.output.replace("\n", "")
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()


def test_image_dataset_checks_and_frame_stacks():
    ds = image_dataset(n_traj=3, length=5, size=8)
    assert isinstance(ds, ImageDataset) and ds.frame_shape == (8, 8, 3)
    stacks = frame_stack_rows(ds, np.array([0, 1, 4, 5, 7]), 3)
    np.testing.assert_array_equal(stacks, [[0, 0, 0], [0, 0, 1], [2, 3, 4], [5, 5, 5], [5, 6, 7]])
    with pytest.raises(DatasetError, match="frames for"):
        ImageDataset(name="x", observations=np.zeros((4, 0), np.float32), rewards=None, starts=np.array([0]),
                     lengths=np.array([4]), frames=ArrayFrames(np.zeros((3, 8, 8, 3), np.uint8)))
    assert len(ds.frames_digest) == 64


def test_pixel_task_windows_and_subset_keep_the_state_task_steps():
    recipe = PIXEL_TASKS["halfcheetah-mixed-pixels"]
    starts, lengths = np.arange(0, 50_000, 1000), np.full(50, 1000)
    windows = select_windows(starts, lengths, recipe, 0)
    assert sum(n for _, _, n in windows) == recipe.num_frames and len({t for t, _, _ in windows}) == len(windows)
    assert windows == select_windows(starts, lengths, recipe, 0)
    T = 50_000
    arrays = {"observations": np.arange(T)[:, None].astype(np.float32), "actions": np.zeros((T, 1)), "rewards": np.arange(T),
              "next_observations": np.zeros((T, 1)), "infos/qpos": np.zeros((T, 2)), "infos/qvel": np.zeros((T, 2)),
              "terminals": np.zeros(T, bool)}
    sub = _subset(arrays, windows)
    np.testing.assert_array_equal(sub["rewards"], sub["infos/source_rows"])
    assert sub["timeouts"].sum() == len(windows) and not sub["terminals"].any()


def test_mujoco_gets_the_offscreen_backend_before_any_generator_imports_it():
    """A cold pixel run generates its state task (importing MuJoCo) before it renders, and
    MuJoCo fixes its GL backend at import: the datasets package must set an unset
    MUJOCO_GL first, and leave a user's own choice alone."""
    import os
    import subprocess
    import sys

    probe = ("import os, sys; import prefekf.data.datasets; "
             "assert 'mujoco' not in sys.modules; print(os.environ.get('MUJOCO_GL'))")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "egl"
    out = subprocess.run([sys.executable, "-c", probe], env={**env, "MUJOCO_GL": "osmesa"}, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "osmesa"
