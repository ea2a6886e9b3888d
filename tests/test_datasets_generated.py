"""Tests of the built-in MuJoCo dataset generator (small, fast settings)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

from prefekf.data.datasets import DatasetError, load_d4rl_hdf5  # noqa: E402
from prefekf.data.datasets import mujoco_generated as mg  # noqa: E402

# a small search keeps each generation around a second
SMALL = dict(search_iters=3, search_pop=8, search_horizon=200)
N = 3000


@pytest.fixture
def counter(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []
    real = mg._generate_arrays

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(mg, "_generate_arrays", counting)
    return calls


def test_cache_root_resolution(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("PREFEKF_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert mg.cache_root() == tmp_path / "xdg" / "prefekf"
    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path / "p"))
    assert mg.cache_root() == tmp_path / "p"
    assert mg.cache_root(tmp_path / "explicit") == tmp_path / "explicit"
    p = mg.cached_path("hopper-mixed", seed=3, num_states=1234)
    assert p.parent == tmp_path / "p" / "datasets"
    assert p.name == f"hopper-mixed-seed3-n1234-r{mg.RECIPE_VERSION}.hdf5"
    assert mg.cached_path("hopper-mixed", seed=3, num_states=1234, **SMALL).name != p.name
    with pytest.raises(DatasetError, match="unknown generated task"):
        mg.cached_path("ant-mixed")


def test_generate_schema_cache_determinism_corruption(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, counter: list[int]
) -> None:
    monkeypatch.setenv("PREFEKF_CACHE_DIR", str(tmp_path / "cache"))
    ds = mg.load_generated("hopper-mixed", seed=0, num_states=N, **SMALL)
    assert len(counter) == 1
    path = Path(ds.metadata["cache_path"])
    assert path.is_file() and path.is_relative_to(tmp_path / "cache")
    assert ds.kind == "generated" and ds.source == "builtin:hopper-mixed" and ds.name == "hopper-mixed"
    assert ds.num_states == N and ds.obs_dim == 11
    md = ds.metadata
    assert md["env_id"] == "Hopper-v5" and md["recipe_version"] == mg.RECIPE_VERSION
    assert set(md["return_quantiles"]) == {"min", "p10", "p50", "p90", "max"}
    assert sum(v["states"] for v in md["composition"].values()) == N

    # schema
    with h5py.File(path) as f:
        obs = f["observations"][()]
        nxt = f["next_observations"][()]
        term, tout = f["terminals"][()], f["timeouts"][()]
        qpos, qvel = f["infos/qpos"][()], f["infos/qvel"][()]
        assert f["actions"].shape == (N, 3) and f["rewards"].shape == (N,)
        assert term.dtype == bool and tout.dtype == bool
        assert qpos.shape == (N, 6) and qvel.shape == (N, 6)
        acts = f["actions"][()]
        policy = f["infos/policy"][()]
    assert np.all(np.abs(acts) <= 1.0)
    assert tout[-1]  # the cut last episode ends with a timeout
    assert term.any()  # hopper falls under noisy policies
    # Hopper observation = qpos[1:] and clipped qvel of the state before the step
    np.testing.assert_allclose(obs[:, :5], qpos[:, 1:], atol=1e-5)
    np.testing.assert_allclose(obs[:, 5:], np.clip(qvel, -10, 10), atol=1e-4)
    inner = ~(term | tout)
    np.testing.assert_array_equal(nxt[:-1][inner[:-1]], obs[1:][inner[:-1]])
    np.testing.assert_array_equal(ds.observations, obs)

    # cached: a second call does not regenerate
    mtime = path.stat().st_mtime_ns
    ds2 = mg.load_generated("hopper-mixed", seed=0, num_states=N, **SMALL)
    assert len(counter) == 1 and path.stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(ds2.observations, ds.observations)

    # deterministic: regenerating from scratch elsewhere gives identical arrays
    ds3 = mg.load_generated("hopper-mixed", seed=0, num_states=N, cache_dir=tmp_path / "other", **SMALL)
    assert len(counter) == 2
    with h5py.File(path) as a, h5py.File(ds3.metadata["cache_path"]) as b:
        for k in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "infos/qpos"):
            np.testing.assert_array_equal(a[k][()], b[k][()], err_msg=k)

    # a corrupt cached file is regenerated
    path.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(DatasetError):
        load_d4rl_hdf5(path)
    ds4 = mg.load_generated("hopper-mixed", seed=0, num_states=N, **SMALL)
    assert len(counter) == 3
    np.testing.assert_array_equal(ds4.observations, ds.observations)
    # ... and so is a truncated one
    with h5py.File(path, "r+") as f:
        del f["rewards"]
    mg.load_generated("hopper-mixed", seed=0, num_states=N, **SMALL)
    assert len(counter) == 4

    # returns are diverse: the 10-90 % spread dwarfs what random actions achieve
    rets = ds.trajectory_returns()
    starts_policy = policy[ds.starts]
    random_rets = rets[starts_policy == -1]
    assert random_rets.size >= 3
    spread = np.percentile(rets, 90) - np.percentile(rets, 10)
    assert spread > 3 * abs(random_rets.mean()), (spread, random_rets.mean())
    assert rets.max() > 10 * abs(random_rets.mean())


def test_other_seed_differs(tmp_path: Path) -> None:
    a = mg.load_generated("halfcheetah-mixed", seed=0, num_states=600, cache_dir=tmp_path, max_episode_steps=100, search_iters=1, search_pop=4, search_horizon=50)
    b = mg.load_generated("halfcheetah-mixed", seed=1, num_states=600, cache_dir=tmp_path, max_episode_steps=100, search_iters=1, search_pop=4, search_horizon=50)
    assert a.num_trajectories == 6 and np.all(a.lengths == 100)
    assert not np.array_equal(a.observations, b.observations)


def _flip_byte(path: Path, field: str, index: int) -> None:
    """Set one element of an uncompressed dataset to 1 in the file itself, bypassing HDF5."""
    with h5py.File(path, "r") as f:
        assert f[field].compression is None
        offset = f[field].id.get_offset() + index * f[field].dtype.itemsize
    with open(path, "r+b") as fh:
        fh.seek(offset)
        fh.write(b"\x01")


def test_cache_checksum_catches_changed_flags_and_missing_checksum(
    tmp_path: Path, counter: list[int], caplog: pytest.LogCaptureFixture
) -> None:
    kw = dict(seed=0, num_states=600, cache_dir=tmp_path, max_episode_steps=100, search_iters=1, search_pop=4, search_horizon=50)
    ds = mg.load_generated("halfcheetah-mixed", **kw)
    path = Path(ds.metadata["cache_path"])
    assert len(counter) == 1 and ds.num_trajectories == 6 and ds.metadata["checksum_verified"]

    # the reproduction: bytes changed in the uncompressed 'timeouts' / 'terminals'
    for field in ("timeouts", "terminals"):
        _flip_byte(path, field, 10)
        assert load_d4rl_hdf5(path).num_trajectories == 7  # what an unchecked reader sees
        caplog.clear()
        with caplog.at_level("WARNING", logger="prefekf.data.datasets"):
            again = mg.load_generated("halfcheetah-mixed", **kw)
        assert f"field '{field}' does not match its checksum" in caplog.text and "regenerating" in caplog.text
        assert again.num_trajectories == 6
        np.testing.assert_array_equal(again.observations, ds.observations)
    assert len(counter) == 3

    # a file of this recipe version without checksums (written before them): regenerated once
    with h5py.File(path, "r+") as f:
        del f.attrs["prefekf_checksums"]
    caplog.clear()
    with caplog.at_level("WARNING", logger="prefekf.data.datasets"):
        mg.load_generated("halfcheetah-mixed", **kw)
    assert "no checksum" in caplog.text and len(counter) == 4
    mg.load_generated("halfcheetah-mixed", **kw)
    assert len(counter) == 4


def test_unusable_cache_refused_before_generating(tmp_path: Path, counter: list[int]) -> None:
    kw = dict(seed=0, num_states=600, max_episode_steps=100, search_iters=1, search_pop=4, search_horizon=50)
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(DatasetError, match=r"afile/datasets: cache folder cannot be created") as e:
        mg.load_generated("halfcheetah-mixed", cache_dir=blocker, **kw)
    assert "\n" not in str(e.value)
    target = mg.cached_path("halfcheetah-mixed", cache_dir=tmp_path / "c", **kw)
    (target / "keep").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"cache file path is a folder; prefekf will not remove it"):
        mg.load_generated("halfcheetah-mixed", cache_dir=tmp_path / "c", **kw)
    assert (target / "keep").is_dir()
    assert counter == []  # nothing was computed


def test_reference_build_record_and_comparison(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The package records the reference build of every generated task (dataset seeds 0
    and 1, every field a generated file holds); a cached file is compared with it by its
    checksum record, naming the fields that differ."""
    import json

    from prefekf.data.datasets import list_builtin
    from prefekf.data.datasets import reference_builds as rb

    recorded = rb._recorded()
    assert recorded["recipe_version"] == mg.RECIPE_VERSION
    path = mg.generate_mujoco("hopper-mixed", seed=0, num_states=400, cache_dir=tmp_path, **SMALL)
    with h5py.File(path, "r") as f:
        fields = json.loads(f.attrs["prefekf_checksums"])["datasets"]
    for name in mg.GENERATED_TASKS:
        for seed in (0, 1):
            ref = rb.reference_checksums(name, seed)
            assert ref is not None and set(ref) == set(fields), (name, seed)
    assert rb.reference_checksums("hopper-mixed", 7) is None
    assert rb.compare_with_reference(path, "hopper-mixed", 7)["reference"] is None

    fake = {"tasks": {"hopper-mixed": {"0": dict(fields)}}, "recipe_version": mg.RECIPE_VERSION}
    monkeypatch.setattr(rb, "_recorded", lambda: fake)
    assert rb.compare_with_reference(path, "hopper-mixed", 0) == {"reference": True, "differs": [], "note": "the reference build"}
    fake["tasks"]["hopper-mixed"]["0"]["observations"] = "0" * 64
    check = rb.compare_with_reference(path, "hopper-mixed", 0)
    assert check["reference"] is False and check["differs"] == ["observations"]
    # `prefekf datasets` (list_builtin) reports it for a cached default-size file only
    monkeypatch.setattr(mg, "DEFAULT_NUM_STATES", 400)
    rows = {r["name"]: r for r in list_builtin(cache_dir=tmp_path)}
    assert "reference" not in rows["walker2d-mixed"]
