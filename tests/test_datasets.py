"""Tests of the trajectory-data layer: readers, writer, synthetic task, registry."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from prefekf.data.datasets import (
    BUILTIN_TASKS,
    DEFAULT_TASK,
    DatasetError,
    TrajectoryDataset,
    detect_kind,
    generate_builtin,
    is_minari_dir,
    is_soar_dir,
    list_builtin,
    load_d4rl_hdf5,
    load_dataset,
    load_minari,
    load_soar,
    make_synthetic,
    synthetic_reward,
    write_d4rl_hdf5,
)
from prefekf.data.datasets import minari_dataset

# SOAR data is not part of the repository: tests read it from $PREFEKF_SOAR_DIR or a
# shared/ folder beside the checkout, and skip when it is absent.
SOAR_ROOT = Path(os.environ.get("PREFEKF_SOAR_DIR") or Path(__file__).resolve().parents[2] / "shared" / "data" / "soar")


# --------------------------------------------------------------------------- D4RL


def _write_raw(path: Path, **fields: np.ndarray) -> Path:
    with h5py.File(path, "w") as f:
        for k, v in fields.items():
            f.create_dataset(k, data=v)
    return path


def _d4rl_fields(T: int = 10, obs_dim: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "observations": rng.standard_normal((T, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
        "rewards": np.arange(T, dtype=np.float32),
        "terminals": np.zeros(T, dtype=bool),
        "timeouts": np.zeros(T, dtype=bool),
    }


def test_d4rl_split_at_terminals_and_timeouts(tmp_path: Path) -> None:
    f = _d4rl_fields(10)
    f["terminals"][2] = True  # trajectory 0 = steps 0..2
    f["timeouts"][6] = True  # trajectory 1 = steps 3..6
    # steps 7..9 unfinished -> kept as trajectory 2
    ds = load_d4rl_hdf5(_write_raw(tmp_path / "data.hdf5", **f))
    assert isinstance(ds, TrajectoryDataset)
    assert ds.kind == "d4rl" and ds.name == "data"
    np.testing.assert_array_equal(ds.starts, [0, 3, 7])
    np.testing.assert_array_equal(ds.lengths, [3, 4, 3])
    np.testing.assert_allclose(ds.trajectory_returns(), [0 + 1 + 2, 3 + 4 + 5 + 6, 7 + 8 + 9])
    np.testing.assert_array_equal(ds.observations, f["observations"])
    assert ds.observations.dtype == np.float32 and ds.rewards.dtype == np.float32
    assert ds.metadata["has_timeouts"] is True
    assert ds.metadata["trailing_unfinished"] is True
    assert ds.metadata["num_terminals"] == 1 and ds.metadata["num_timeouts"] == 1


def test_d4rl_terminal_at_last_step_and_both_flags(tmp_path: Path) -> None:
    f = _d4rl_fields(6)
    f["terminals"][[1, 5]] = True
    f["timeouts"][[1, 3]] = True  # step 1 has both flags: one boundary only
    ds = load_d4rl_hdf5(_write_raw(tmp_path / "d.h5", **f))
    np.testing.assert_array_equal(ds.starts, [0, 2, 4])
    np.testing.assert_array_equal(ds.lengths, [2, 2, 2])
    assert ds.metadata["trailing_unfinished"] is False


def test_d4rl_without_timeouts_and_float_flags(tmp_path: Path) -> None:
    f = _d4rl_fields(5)
    del f["timeouts"]
    f["terminals"] = np.array([0, 1, 0, 0, 0], dtype=np.float32)  # old D4RL files used floats
    f["rewards"] = f["rewards"][:, None]  # and [T, 1] rewards
    ds = load_d4rl_hdf5(_write_raw(tmp_path / "old.hdf5", **f))
    np.testing.assert_array_equal(ds.lengths, [2, 3])
    assert ds.metadata["has_timeouts"] is False
    assert "timeouts" in ds.metadata["note"]


def test_d4rl_write_roundtrip_atomic(tmp_path: Path) -> None:
    f = _d4rl_fields(8)
    f["timeouts"][3] = True
    qpos, qvel = np.ones((8, 4)), np.zeros((8, 5))
    out = tmp_path / "sub" / "w.hdf5"
    md = {"env_id": "X-v0", "quantiles": {"p10": 1.5}, "n": 3}
    write_d4rl_hdf5(out, **f, qpos=qpos, qvel=qvel, next_observations=f["observations"] + 1, metadata=md)
    assert out.exists()
    assert [p.name for p in out.parent.iterdir()] == ["w.hdf5"]  # no temp file left behind
    with h5py.File(out) as h:
        assert set(h.keys()) >= {"observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "infos"}
        assert h["infos/qpos"].shape == (8, 4) and h["terminals"].dtype == bool
        assert h.attrs["env_id"] == "X-v0"
    ds = load_d4rl_hdf5(out)
    np.testing.assert_array_equal(ds.lengths, [4, 4])
    assert ds.metadata["env_id"] == "X-v0" and ds.metadata["quantiles"] == {"p10": 1.5}
    assert set(ds.metadata["optional_fields"]) == {"timeouts", "next_observations", "infos/qpos", "infos/qvel"}
    json.dumps(ds.metadata)  # JSON-serialisable


def test_d4rl_errors_name_file_and_field(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"missing\.hdf5: no such file"):
        load_d4rl_hdf5(tmp_path / "missing.hdf5")

    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"this is not hdf5" * 10)
    with pytest.raises(DatasetError, match=r"junk\.hdf5: not an HDF5 file"):
        load_d4rl_hdf5(junk)

    f = _d4rl_fields(10)
    del f["rewards"]
    with pytest.raises(DatasetError, match=r"a\.hdf5: missing required field 'rewards'"):
        load_d4rl_hdf5(_write_raw(tmp_path / "a.hdf5", **f))

    f = _d4rl_fields(1000)
    f["rewards"] = f["rewards"][:999]
    with pytest.raises(
        DatasetError, match=r"data\.hdf5: field 'rewards' has 999 rows, expected 1000 \(same as 'observations'\)"
    ):
        load_d4rl_hdf5(_write_raw(tmp_path / "data.hdf5", **f))

    f = _d4rl_fields(10)
    f["observations"][4, 1] = np.nan
    with pytest.raises(DatasetError, match=r"nan\.hdf5: field 'observations' has a non-finite value.*row 4"):
        load_d4rl_hdf5(_write_raw(tmp_path / "nan.hdf5", **f))

    f = _d4rl_fields(10)
    f["actions"][7, 0] = np.nan
    with pytest.raises(DatasetError, match=r"nan2\.hdf5: field 'actions'"):
        load_d4rl_hdf5(_write_raw(tmp_path / "nan2.hdf5", **f))

    f = _d4rl_fields(10)
    f["observations"] = f["observations"][:, 0]
    with pytest.raises(DatasetError, match=r"flat\.hdf5: field 'observations' must be 2-D"):
        load_d4rl_hdf5(_write_raw(tmp_path / "flat.hdf5", **f))

    with pytest.raises(DatasetError, match=r"w\.hdf5: field 'rewards' has 9 rows, expected 10"):
        g = _d4rl_fields(10)
        g["rewards"] = g["rewards"][:9]
        write_d4rl_hdf5(tmp_path / "w.hdf5", **g)
    assert not (tmp_path / "w.hdf5").exists()


# --------------------------------------------------------------------------- Minari


def _make_minari(root: Path, monkeypatch: pytest.MonkeyPatch, dataset_id: str = "prefekf-test/pendulum-v0"):
    gym = pytest.importorskip("gymnasium")
    minari = pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    lengths = [7, 12, 5, 12]
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=12))
    env.action_space.seed(0)
    rewards = []
    for ep, L in enumerate(lengths):
        env.reset(seed=ep)
        rs = []
        for t in range(L):
            _, r, _, trunc, _ = env.step(env.action_space.sample())
            rs.append(r)
            if trunc:
                break
        rewards.append(np.asarray(rs))
    # episodes 0 and 2 end early (neither terminated nor truncated); minari still stores them
    # once the next reset() happens -- reset once more to flush the last one.
    env.reset(seed=99)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset(dataset_id=dataset_id, algorithm_name="random")
    return root / dataset_id, lengths, rewards


def test_minari_roundtrip(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds_dir, lengths, rewards = _make_minari(tmp_path / "minari", monkeypatch)
    assert is_minari_dir(ds_dir) and is_minari_dir(ds_dir / "data")
    assert not is_minari_dir(tmp_path)
    ds = load_minari(ds_dir)
    assert ds.kind == "minari" and ds.metadata["reader"] == "minari"
    assert ds.metadata["dataset_id"] == "prefekf-test/pendulum-v0"
    assert ds.metadata["env_id"] == "Pendulum-v1"
    assert ds.obs_dim == 3
    np.testing.assert_array_equal(ds.lengths, lengths)  # final observation dropped
    np.testing.assert_allclose(ds.trajectory_returns(), [r.sum() for r in rewards], rtol=1e-5)
    # the direct HDF5 reader agrees with the minari API
    eps = minari_dataset._episodes_via_hdf5(ds_dir / "data")
    assert [e["rewards"].shape[0] for e in eps] == lengths
    monkeypatch.setattr(minari_dataset, "_episodes_via_minari", _raise_import_error)
    ds2 = load_minari(ds_dir / "data")
    assert ds2.metadata["reader"] == "h5py"
    np.testing.assert_array_equal(ds2.observations, ds.observations)
    np.testing.assert_array_equal(ds2.rewards, ds.rewards)
    # detection through the registry
    assert detect_kind(ds_dir) == "minari"
    assert load_dataset(str(ds_dir)).num_trajectories == len(lengths)


def _raise_import_error(*_a, **_k):
    raise ImportError("minari unavailable (simulated)")


def test_minari_dict_observations_flattened_sorted(tmp_path: Path) -> None:
    d = tmp_path / "ds" / "data"
    d.mkdir(parents=True)
    (d / "metadata.json").write_text(json.dumps({"dataset_id": "x/dict-v0", "total_episodes": 1, "data_format": "hdf5"}))
    with h5py.File(d / "main_data.hdf5", "w") as f:
        g = f.create_group("episode_0")
        g.create_dataset("observations/b", data=np.arange(4, dtype=np.float32)[:, None] * np.ones((1, 2)))
        g.create_dataset("observations/a", data=-np.arange(4, dtype=np.float32))
        g.create_dataset("rewards", data=np.ones(3))
        g.create_dataset("terminations", data=np.array([False, False, True]))
        g.create_dataset("truncations", data=np.zeros(3, dtype=bool))
        g.create_dataset("actions", data=np.zeros((3, 1)))
    ds = minari_dataset._episodes_via_hdf5(d)
    assert len(ds) == 1
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(minari_dataset, "_episodes_via_minari", _raise_import_error)
    try:
        out = load_minari(tmp_path / "ds")
    finally:
        monkeypatch.undo()
    assert out.metadata["observation_keys"] == ["a", "b"]
    np.testing.assert_array_equal(out.observations, [[0, 0, 0], [-1, 1, 1], [-2, 2, 2]])


def test_minari_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such directory"):
        load_minari(tmp_path / "nope")
    with pytest.raises(DatasetError, match="not a Minari dataset folder"):
        load_minari(tmp_path)


# --------------------------------------------------------------------------- SOAR


def _soar_tasks() -> list[Path]:
    if not SOAR_ROOT.is_dir():
        return []
    return sorted(p.parent for p in SOAR_ROOT.glob("*/*/meta.json"))


def test_soar_real_data() -> None:
    tasks = _soar_tasks()
    if not tasks:
        pytest.skip(f"SOAR data not found at {SOAR_ROOT}")
    for task in tasks:
        meta = json.loads((task / "meta.json").read_text())
        assert is_soar_dir(task)
        ds = load_soar(task)
        n_s, n_f = meta["counts"]["success"], meta["counts"]["failure"]
        assert ds.kind == "soar" and ds.obs_dim == 7
        assert ds.num_trajectories == n_s + n_f
        assert ds.success is not None and int(ds.success.sum()) == n_s and int((~ds.success).sum()) == n_f
        assert np.all(ds.success[:n_s]) and not np.any(ds.success[n_s:])
        assert np.all(ds.rewards == 0)
        assert ds.metadata["canonical_task"] == meta["canonical_task"]
        assert ds.name == meta["task_slug"]
        # masks honoured: lengths = number of valid steps, data = masked-in proprio rows
        masks = np.load(task / "success" / "masks.npy")
        proprio = np.load(task / "success" / "proprio.npy")
        np.testing.assert_array_equal(ds.lengths[:n_s], masks.sum(axis=1))
        np.testing.assert_array_equal(ds.observations[: ds.lengths[0]], proprio[0][masks[0]])
        assert ds.num_states == int(masks.sum() + np.load(task / "failure" / "masks.npy").sum())
    assert detect_kind(tasks[0]) == "soar"


def _write_soar(root: Path, n_s: int = 3, n_f: int = 2, H: int = 6, D: int = 7) -> Path:
    rng = np.random.default_rng(1)
    for split, n, ret in (("success", n_s, 1.0), ("failure", n_f, 0.0)):
        d = root / split
        d.mkdir(parents=True)
        np.save(d / "proprio.npy", rng.standard_normal((n, H, D)).astype(np.float32))
        np.save(d / "masks.npy", np.ones((n, H), dtype=bool))
        np.save(d / "returns.npy", np.full(n, ret))
    (root / "meta.json").write_text(json.dumps({"task_slug": "toy", "counts": {"success": n_s, "failure": n_f}}))
    return root


def test_soar_partial_and_noncontiguous_masks(tmp_path: Path) -> None:
    task = _write_soar(tmp_path / "toy")
    masks = np.ones((3, 6), dtype=bool)
    masks[0, 4:] = False  # prefix of 4
    masks[1] = [True, False, True, True, False, True]  # not a prefix: steps 0, 2, 3, 5
    masks[2] = False  # empty -> dropped
    np.save(task / "success" / "masks.npy", masks)
    proprio = np.load(task / "success" / "proprio.npy")
    proprio[0, 5] = np.nan  # masked out: must not matter
    np.save(task / "success" / "proprio.npy", proprio)
    ds = load_soar(task)
    np.testing.assert_array_equal(ds.lengths, [4, 4, 6, 6])
    np.testing.assert_array_equal(ds.success, [True, True, False, False])
    np.testing.assert_array_equal(ds.observations[0:4], proprio[0, :4])
    np.testing.assert_array_equal(ds.observations[4:8], proprio[1, [0, 2, 3, 5]])
    assert ds.metadata["num_dropped_empty"] == 1 and ds.metadata["masks_all_prefix"] is False
    assert ds.metadata["num_success"] == 2 and ds.metadata["num_failure"] == 2


def test_soar_errors_name_file_and_field(tmp_path: Path) -> None:
    task = _write_soar(tmp_path / "a")
    (task / "failure" / "masks.npy").unlink()
    with pytest.raises(DatasetError, match=r"failure/masks\.npy: missing file \(field 'masks'\)"):
        load_soar(task)

    task = _write_soar(tmp_path / "b")
    np.save(task / "success" / "masks.npy", np.ones((3, 5), dtype=bool))
    with pytest.raises(DatasetError, match=r"success/masks\.npy: field 'masks' has shape \(3, 5\), expected \(3, 6\)"):
        load_soar(task)

    task = _write_soar(tmp_path / "c")
    p = np.load(task / "failure" / "proprio.npy")
    p[1, 2, 3] = np.nan
    np.save(task / "failure" / "proprio.npy", p)
    with pytest.raises(DatasetError, match=r"failure/proprio\.npy: field 'proprio' has a non-finite value.*rollout 1, step 2"):
        load_soar(task)

    task = _write_soar(tmp_path / "d")
    np.save(task / "success" / "returns.npy", np.ones(2))
    with pytest.raises(DatasetError, match=r"success/returns\.npy: field 'returns' has shape"):
        load_soar(task)

    task = tmp_path / "e"
    (task / "success").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"e/failure: missing folder"):
        load_soar(task)
    assert not is_soar_dir(task)


# --------------------------------------------------------------------------- synthetic


def test_synthetic_known_reward_and_determinism() -> None:
    a = make_synthetic(seed=3)
    b = make_synthetic(seed=3)
    c = make_synthetic(seed=4)
    assert a.kind == "synthetic" and a.source == "builtin:synthetic"
    assert a.num_trajectories == 60 and a.num_states == 6000 and a.obs_dim == 4
    np.testing.assert_array_equal(a.observations, b.observations)
    assert not np.array_equal(a.observations, c.observations)
    np.testing.assert_allclose(a.rewards, synthetic_reward(a.observations), rtol=1e-6)
    s = np.array([[0.5, -1.0, 2.0, 0.1]])
    w = np.array([1.0, -1 / np.sqrt(2), 1 / np.sqrt(3), -0.5])
    np.testing.assert_allclose(synthetic_reward(s), np.tanh(s @ w) + 0.5 * s[:, 0], rtol=1e-6)
    rets = a.trajectory_returns()
    assert np.percentile(rets, 90) - np.percentile(rets, 10) > 0.5 * np.abs(rets).mean()  # diverse quality
    # no global RNG state touched
    np.random.seed(0)
    x = np.random.rand()
    np.random.seed(0)
    make_synthetic(seed=1, num_trajectories=5, length=7, obs_dim=2)
    assert np.random.rand() == x


# --------------------------------------------------------------------------- registry


def test_registry_detection_and_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path / "cache"))
    assert DEFAULT_TASK == "halfcheetah-mixed"
    assert {"halfcheetah-mixed", "hopper-mixed", "walker2d-mixed", "synthetic"} <= set(BUILTIN_TASKS)
    rows = list_builtin()
    assert [r["name"] for r in rows] == list(BUILTIN_TASKS)
    assert sum(r["default"] for r in rows) == 1
    assert load_dataset("synthetic").kind == "synthetic"
    assert detect_kind("default") == "builtin" and detect_kind("Hopper-Mixed") == "builtin"

    f = _d4rl_fields(6)
    f["terminals"][2] = True
    h5 = _write_raw(tmp_path / "x.h5", **f)
    ds = load_dataset(h5)
    assert ds.kind == "d4rl" and ds.num_trajectories == 2
    assert load_dataset(str(h5)).num_trajectories == 2

    with pytest.raises(DatasetError, match=r"no-such-task.*halfcheetah-mixed.*synthetic"):
        load_dataset("no-such-task")
    with pytest.raises(DatasetError, match="halfcheetah-mixed"):
        load_dataset(tmp_path / "missing.hdf5")
    (tmp_path / "emptydir").mkdir()
    with pytest.raises(DatasetError, match="unrecognised dataset folder"):
        load_dataset(tmp_path / "emptydir")

    path = generate_builtin("synthetic", seed=2)
    assert path.is_file() and path.is_relative_to(tmp_path / "cache")
    back = load_d4rl_hdf5(path)
    ref = make_synthetic(seed=2)
    np.testing.assert_array_equal(back.observations, ref.observations)
    np.testing.assert_array_equal(back.lengths, ref.lengths)
    with pytest.raises(DatasetError, match="not a built-in dataset name"):
        generate_builtin("nope")
