"""Readers a user can trust: cache checksums, one-line errors naming file and field,
datasets without rewards, and no optional package imported by the data layer."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from prefekf.data.datasets import (
    DatasetError,
    TrajectoryDataset,
    generate_builtin,
    load_d4rl_hdf5,
    load_dataset,
    load_minari,
    load_soar,
    make_synthetic,
    write_d4rl_hdf5,
)
from prefekf.data.datasets import cache as cache_mod
from prefekf.data.datasets import minari_dataset
from prefekf.data.datasets.d4rl_hdf5 import CHECKSUM_ATTR, dataset_sha256

SRC = Path(__file__).resolve().parents[1] / "src"
# Subprocess prelude: load prefekf.data.datasets without running prefekf/__init__.py (which
# imports JAX and every posterior method: slow, and not what the data layer needs).
_STUB_PARENT = (
    "import sys, types\n"
    "pkg = types.ModuleType('prefekf')\n"
    f"pkg.__path__ = [{str(SRC / 'prefekf')!r}]\n"
    "sys.modules['prefekf'] = pkg\n"
)


def _one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    msg = str(exc.value)
    assert "\n" not in msg, msg
    assert isinstance(exc.value, DatasetError)
    return msg


def _fields(T: int = 12, obs_dim: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "observations": rng.standard_normal((T, obs_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
        "rewards": np.arange(T, dtype=np.float32),
        "terminals": np.zeros(T, dtype=bool),
        "timeouts": np.zeros(T, dtype=bool),
    }


def _write_raw(path: Path, **fields: np.ndarray) -> Path:
    with h5py.File(path, "w") as f:
        for k, v in fields.items():
            f.create_dataset(k, data=v)
    return path


def _flip_bytes(path: Path, field: str, index: int, value: int = 1) -> None:
    """Change one byte of an uncompressed dataset in the file itself, bypassing HDF5."""
    with h5py.File(path, "r") as f:
        dset = f[field]
        assert dset.compression is None, "the attack needs an uncompressed field"
        offset = dset.id.get_offset()
        itemsize = dset.dtype.itemsize
    with open(path, "r+b") as fh:
        fh.seek(offset + index * itemsize)
        fh.write(bytes([value]))


# --------------------------------------------------------------------------- checksums


def test_checksum_is_sha256_of_header_and_bytes() -> None:
    import hashlib

    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    expected = hashlib.sha256(b"<f4|(2, 3)|" + a.tobytes()).hexdigest()
    assert dataset_sha256(a) == expected
    assert dataset_sha256(a.astype(">f4")) == expected  # byte order does not matter
    assert dataset_sha256(a.reshape(3, 2)) != expected  # the shape does
    assert dataset_sha256(a.T) == dataset_sha256(np.ascontiguousarray(a.T))


def test_written_file_verifies_and_names_a_changed_field(tmp_path: Path) -> None:
    f = _fields(50)
    f["timeouts"][[9, 19, 29, 39, 49]] = True
    path = write_d4rl_hdf5(tmp_path / "d.hdf5", **f, metadata={"k": 1})
    with h5py.File(path) as h:
        record = json.loads(h.attrs[CHECKSUM_ATTR])
        assert set(record["datasets"]) == {"observations", "actions", "rewards", "terminals", "timeouts"}
        assert record["datasets"]["rewards"] == dataset_sha256(f["rewards"])
    ds = load_d4rl_hdf5(path, verify_checksum=True)
    assert ds.num_trajectories == 5 and ds.metadata["checksum_verified"] is True
    assert CHECKSUM_ATTR not in ds.metadata["attrs"]

    # the reproduction: bytes changed in the uncompressed 'terminals' -> more trajectories
    _flip_bytes(path, "terminals", 3)
    assert load_d4rl_hdf5(path).num_trajectories == 6  # unverified reading cannot notice
    with pytest.raises(DatasetError, match=r"d\.hdf5: field 'terminals' does not match its checksum") as e:
        load_d4rl_hdf5(path, verify_checksum=True)
    _one_line(e)

    path = write_d4rl_hdf5(tmp_path / "e.hdf5", **f, metadata={"k": 1})
    with h5py.File(path, "r+") as h:
        h.attrs["prefekf_metadata"] = json.dumps({"k": 2})
    with pytest.raises(DatasetError, match=r"e\.hdf5: attribute 'prefekf_metadata' does not match"):
        load_d4rl_hdf5(path, verify_checksum=True)
    path = write_d4rl_hdf5(tmp_path / "g.hdf5", **f)
    with h5py.File(path, "r+") as h:
        h.create_dataset("infos/extra", data=np.zeros(50))
    with pytest.raises(DatasetError, match=r"g\.hdf5: field 'infos/extra' is not in the checksum record"):
        load_d4rl_hdf5(path, verify_checksum=True)
    with pytest.raises(DatasetError, match=r"h\.hdf5: no checksum \(attribute 'prefekf_checksums' missing\)"):
        load_d4rl_hdf5(_write_raw(tmp_path / "h.hdf5", **f), verify_checksum=True)
    assert load_d4rl_hdf5(tmp_path / "h.hdf5").num_states == 50  # user files need none


def test_synthetic_export_rewritten_when_its_bytes_change(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = generate_builtin("synthetic", seed=0, cache_dir=tmp_path)
    ref = make_synthetic(seed=0)
    _flip_bytes(path, "timeouts", 5)
    assert load_d4rl_hdf5(path).num_trajectories == ref.num_trajectories + 1
    with caplog.at_level(logging.WARNING, logger="prefekf.data.datasets"):
        again = generate_builtin("synthetic", seed=0, cache_dir=tmp_path)
    assert "field 'timeouts' does not match its checksum" in caplog.text
    back = load_d4rl_hdf5(again, verify_checksum=True)
    np.testing.assert_array_equal(back.lengths, ref.lengths)
    # a file without a checksum (an older export) is stale: rewritten once, then reused
    with h5py.File(path, "r+") as h:
        del h.attrs[CHECKSUM_ATTR]
    generate_builtin("synthetic", seed=0, cache_dir=tmp_path)
    mtime = path.stat().st_mtime_ns
    load_d4rl_hdf5(path, verify_checksum=True)
    generate_builtin("synthetic", seed=0, cache_dir=tmp_path)
    assert path.stat().st_mtime_ns == mtime


# --------------------------------------------------------------------------- cache and OS errors


def test_cache_folder_that_cannot_be_created_or_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(DatasetError, match=r"afile/datasets: cache folder cannot be created .*PREFEKF_CACHE_DIR") as e:
        generate_builtin("synthetic", cache_dir=blocker)
    _one_line(e)

    def denied(*_a, **_k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(cache_mod.tempfile, "mkstemp", denied)
    with pytest.raises(DatasetError, match=r"datasets: cache folder is not writable \(Permission denied\)") as e:
        generate_builtin("synthetic", cache_dir=tmp_path / "c")
    _one_line(e)


def test_read_only_cache_folder_for_real(tmp_path: Path) -> None:
    """A real permission error (root bypasses permissions, so this runs for other users)."""
    if os.geteuid() == 0:
        pytest.skip("root can write into a 0555 folder; the monkeypatched test above covers root")
    (tmp_path / "datasets").mkdir()
    os.chmod(tmp_path / "datasets", 0o555)
    try:
        with pytest.raises(DatasetError, match=r"datasets: cache folder is not writable \(Permission denied\)") as e:
            generate_builtin("synthetic", cache_dir=tmp_path)
        _one_line(e)
    finally:
        os.chmod(tmp_path / "datasets", 0o755)


def test_cache_file_replaced_by_a_folder_is_reported_not_removed(tmp_path: Path) -> None:
    target = tmp_path / "datasets" / "synthetic-seed0.hdf5"
    (target / "mine").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"synthetic-seed0\.hdf5: cache file path is a folder; prefekf will not remove it") as e:
        generate_builtin("synthetic", cache_dir=tmp_path)
    _one_line(e)
    assert (target / "mine").is_dir()


def test_os_errors_while_writing_are_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    f = _fields(20)
    # the target is a folder: os.replace fails
    (tmp_path / "dir.hdf5").mkdir()
    with pytest.raises(DatasetError, match=r"dir\.hdf5: cannot write the file \(Is a directory\)") as e:
        write_d4rl_hdf5(tmp_path / "dir.hdf5", **f)
    _one_line(e)
    assert [p.name for p in tmp_path.iterdir()] == ["dir.hdf5"]  # no temp file left
    # a disk that fills up during the write (the error comes from the one write call)
    real_fdopen = os.fdopen

    class _Full:
        def __init__(self, fd: int) -> None:
            self.fh = real_fdopen(fd, "wb")

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, _data):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr("prefekf.data.datasets.d4rl_hdf5.os.fdopen", lambda fd, mode: _Full(fd))
    with pytest.raises(DatasetError, match=r"full\.hdf5: cannot write the file \(No space left on device\)") as e:
        write_d4rl_hdf5(tmp_path / "full.hdf5", **f)
    _one_line(e)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.hdf5"]


def test_file_size_limit_is_a_real_os_error_on_write(tmp_path: Path) -> None:
    """RLIMIT_FSIZE makes the kernel refuse the write (EFBIG), as a full disk would."""
    script = _STUB_PARENT + textwrap.dedent(
        f"""
        import resource, signal
        import numpy as np
        from prefekf.data.datasets import DatasetError, write_d4rl_hdf5
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))
        T = 4000
        try:
            write_d4rl_hdf5({str(tmp_path / "big.hdf5")!r}, np.ones((T, 8)), np.zeros((T, 2)), np.zeros(T),
                            np.zeros(T, bool), np.zeros(T, bool), compression=None)
        except DatasetError as exc:
            print("ERR", exc)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"ERR {tmp_path / 'big.hdf5'}: cannot write the file (File too large)"
    assert proc.stderr == ""
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- reader errors


def test_observations_without_features(tmp_path: Path) -> None:
    f = _fields(10)
    f["observations"] = np.zeros((10, 0), dtype=np.float32)
    with pytest.raises(DatasetError, match=r"zero\.hdf5: field 'observations' has shape \(10, 0\): no state features") as e:
        load_dataset(_write_raw(tmp_path / "zero.hdf5", **f))
    _one_line(e)
    with pytest.raises(DatasetError, match=r"mine: field 'observations' has shape \(4, 0\)"):
        TrajectoryDataset("x", np.zeros((4, 0)), np.zeros(4), np.array([0]), np.array([4]), source="mine")


def _minari_dir(root: Path, episodes: list[dict[str, np.ndarray]], meta: object | None = None) -> Path:
    d = root / "data"
    d.mkdir(parents=True)
    meta = {"dataset_id": "x/test-v0", "data_format": "hdf5"} if meta is None else meta
    (d / "metadata.json").write_text(json.dumps(meta))
    with h5py.File(d / "main_data.hdf5", "w") as f:
        for i, ep in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            for k, v in ep.items():
                g.create_dataset(k, data=v)
    return root


def run_episode(T: int = 3, D: int = 2, rewards: bool = True) -> dict[str, np.ndarray]:
    ep = {
        "observations": np.arange((T + 1) * D, dtype=np.float32).reshape(T + 1, D),
        "actions": np.zeros((T, 1)),
        "terminations": np.zeros(T, dtype=bool),
        "truncations": np.r_[np.zeros(T - 1, dtype=bool), True],
    }
    if rewards:
        ep["rewards"] = np.ones(T)
    return ep


@pytest.mark.parametrize("meta", [[], "text", 3, None])
def test_minari_metadata_not_an_object(tmp_path: Path, meta: object) -> None:
    root = _minari_dir(tmp_path / "m", [run_episode()], meta={"_": 0})
    (root / "data" / "metadata.json").write_text(json.dumps(meta))
    kind = {list: "list", str: "str", int: "int", type(None): "NoneType"}[type(meta)]
    with pytest.raises(DatasetError, match=rf"m/data/metadata\.json: expected a JSON object .*got a JSON {kind}") as e:
        load_dataset(root)
    _one_line(e)


def test_minari_field_errors_name_episode_and_field(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(minari_dataset, "_episodes_via_minari", _no_minari)
    bad = run_episode()
    bad["rewards"] = np.array([b"a", b"b", b"c"])
    with pytest.raises(DatasetError, match=r"main_data\.hdf5: episode 0: field 'rewards' has non-numeric dtype") as e:
        load_minari(_minari_dir(tmp_path / "a", [bad]))
    _one_line(e)
    flat = run_episode()
    flat["observations"] = np.zeros((4, 0), dtype=np.float32)
    with pytest.raises(DatasetError, match=r"episode 0: field 'observations' has shape \(4, 0\): no state features"):
        load_minari(_minari_dir(tmp_path / "b", [flat]))
    with pytest.raises(DatasetError, match=r"episode 1: field 'rewards' is present in some episodes but not in others"):
        load_minari(_minari_dir(tmp_path / "c", [run_episode(), run_episode(rewards=False)]), require_rewards=False)


def _no_minari(*_a, **_k):
    raise ImportError("minari unavailable (simulated)")


def _soar(root: Path, n_s: int = 2, n_f: int = 2, H: int = 5, D: int = 7) -> Path:
    rng = np.random.default_rng(3)
    for split, n, ret in (("success", n_s, 1.0), ("failure", n_f, 0.0)):
        d = root / split
        d.mkdir(parents=True)
        np.save(d / "proprio.npy", rng.standard_normal((n, H, D)).astype(np.float32))
        np.save(d / "masks.npy", np.ones((n, H), dtype=bool))
        np.save(d / "returns.npy", np.full(n, ret))
    (root / "meta.json").write_text(json.dumps({"task_slug": "toy"}))
    return root


def test_soar_returns_holding_strings(tmp_path: Path) -> None:
    task = _soar(tmp_path / "t")
    np.save(task / "success" / "returns.npy", np.array(["1.0", "1.0"]))
    with pytest.raises(DatasetError, match=r"t/success/returns\.npy: field 'returns' has non-numeric dtype <U3") as e:
        load_dataset(task)
    _one_line(e)


def test_soar_meta_counts_that_are_not_numbers_are_only_logged(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    task = _soar(tmp_path / "t")
    (task / "meta.json").write_text(json.dumps({"task_slug": "toy", "counts": {"success": "abc"}}))
    with caplog.at_level(logging.WARNING, logger="prefekf.data.datasets"):
        assert load_soar(task).num_trajectories == 4
    assert "counts success=abc" in caplog.text


def test_soar_without_usable_failures_or_successes(tmp_path: Path) -> None:
    task = _soar(tmp_path / "nofail", n_f=0)
    with pytest.raises(
        DatasetError, match=r"nofail: a SOAR task needs at least one success and one failure .*found 2 in success/ and 0 in failure/"
    ) as e:
        load_soar(task)
    _one_line(e)
    task = _soar(tmp_path / "masked")
    np.save(task / "success" / "masks.npy", np.zeros((2, 5), dtype=bool))  # no usable success
    with pytest.raises(DatasetError, match=r"masked: a SOAR task needs at least one success.*2 rollout\(s\) with an all-False 'masks' dropped"):
        load_soar(task)
    task = _soar(tmp_path / "flat", D=0)
    with pytest.raises(DatasetError, match=r"flat/success/proprio\.npy: field 'proprio' has shape \(2, 5, 0\)"):
        load_soar(task)


# --------------------------------------------------------------------------- no rewards


def test_d4rl_without_rewards_only_when_asked(tmp_path: Path) -> None:
    f = _fields(12)
    f["terminals"][[3, 7]] = True
    del f["rewards"]
    path = _write_raw(tmp_path / "own.hdf5", **f)
    with pytest.raises(DatasetError, match=r"own\.hdf5: missing required field 'rewards' \(.*require_rewards=False\)") as e:
        load_dataset(path)
    _one_line(e)
    ds = load_dataset(path, require_rewards=False)
    assert ds.rewards is None and not ds.has_rewards and ds.metadata["has_rewards"] is False
    np.testing.assert_array_equal(ds.lengths, [4, 4, 4])
    s = ds.summary()
    assert s["has_rewards"] is False and s["return_min"] is s["return_mean"] is s["return_max"] is None
    assert json.loads(json.dumps(s))["return_mean"] is None  # null, not NaN
    with pytest.raises(DatasetError, match=r"own\.hdf5: no field 'rewards'"):
        ds.trajectory_returns()
    # a file that has rewards keeps them when they are optional
    g = _fields(12)
    with_r = load_d4rl_hdf5(_write_raw(tmp_path / "r.hdf5", **g), require_rewards=False)
    np.testing.assert_array_equal(with_r.rewards, g["rewards"])
    assert with_r.summary()["return_mean"] == pytest.approx(g["rewards"].sum())


def test_minari_without_rewards_only_when_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(minari_dataset, "_episodes_via_minari", _no_minari)
    root = _minari_dir(tmp_path / "own", [run_episode(3, rewards=False), run_episode(5, rewards=False)])
    with pytest.raises(DatasetError, match=r"episode 'episode_0' is missing field 'rewards' \(.*require_rewards=False\)"):
        load_dataset(root)
    ds = load_dataset(root, require_rewards=False)
    assert ds.rewards is None and ds.metadata["has_rewards"] is False
    np.testing.assert_array_equal(ds.lengths, [3, 5])
    assert ds.summary()["return_max"] is None


def test_minari_without_rewards_written_by_minari(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A dataset made by minari's own DataCollector, its rewards removed afterwards."""
    gym = pytest.importorskip("gymnasium")
    minari = pytest.importorskip("minari")
    import warnings

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=6))
    env.action_space.seed(0)
    for ep in range(2):
        env.reset(seed=ep)
        for _ in range(6):
            env.step(env.action_space.sample())
    env.reset(seed=9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.create_dataset(dataset_id="prefekf-test/norew-v0", algorithm_name="random")
    root = tmp_path / "prefekf-test" / "norew-v0"
    with h5py.File(root / "data" / "main_data.hdf5", "r+") as f:
        for k in list(f.keys()):
            del f[k]["rewards"]
    ds = load_minari(root, require_rewards=False)
    assert ds.rewards is None and ds.num_trajectories == 2 and ds.obs_dim == 3
    assert ds.metadata["reader"] == "h5py"  # minari's own reader needs rewards: not tried
    np.testing.assert_array_equal(ds.lengths, [6, 6])


# --------------------------------------------------------------------------- optional packages


def test_require_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    from prefekf.common.extras import MissingExtraError, require

    assert require("json", "x", "y") is json
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail like a missing package
    with pytest.raises(MissingExtraError) as e:
        require("ray", "sweeps", "prefekf sweep")
    assert str(e.value) == "prefekf sweep needs Ray: pip install 'prefekf[sweeps]'"
    assert isinstance(e.value, ImportError)
    with pytest.raises(ImportError, match=r"^feature needs prefekf_no_such_pkg: pip install 'prefekf\[mcmc\]'$"):
        require("prefekf_no_such_pkg.sub", "mcmc", "feature")


def test_require_reports_a_broken_dependency(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from prefekf.common.extras import MissingExtraError, require

    (tmp_path / "brokenpkg_for_test.py").write_text("import prefekf_missing_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(MissingExtraError) as e:
        require("brokenpkg_for_test", "app", "prefekf serve")
    msg = str(e.value)
    assert msg.startswith("prefekf serve needs brokenpkg_for_test: pip install 'prefekf[app]' (importing")
    assert "prefekf_missing_dependency_xyz" in msg and "\n" not in msg


def test_data_layer_imports_no_optional_package(tmp_path: Path) -> None:
    """With Ray, BlackJAX, Minari, PyYAML and JAX made unimportable, the data layer still
    imports and reads a Minari folder through its h5py fallback."""
    root = _minari_dir(tmp_path / "m", [run_episode(4)])
    script = textwrap.dedent(
        """
        import importlib.abc, sys
        BLOCKED = {"ray", "blackjax", "minari", "yaml", "dynamax", "jax", "jaxlib", "fastapi", "rliable"}

        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
                return None

        sys.meta_path.insert(0, Block())
        """
    ) + _STUB_PARENT + textwrap.dedent(
        f"""
        import prefekf.common.extras
        import prefekf.data.datasets as d
        loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED | {{"h5py", "gymnasium", "mujoco"}})
        print("at-import", loaded)
        ds = d.load_dataset({str(root)!r})
        print("reader", ds.metadata["reader"], ds.num_states)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "at-import []" in proc.stdout
    assert "reader h5py 4" in proc.stdout


def test_pyproject_core_is_lean_and_dev_has_every_extra() -> None:
    import tomllib

    project = tomllib.loads((SRC.parent / "pyproject.toml").read_text())["project"]

    def names(reqs: list[str]) -> set[str]:
        import re

        return {re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0].lower() for r in reqs}

    core = names(project["dependencies"])
    assert {"jax", "numpy", "h5py", "gymnasium", "typer"} <= core
    assert not core & {"ray", "blackjax", "minari", "pyyaml", "dynamax", "fastapi", "uvicorn", "rliable", "pytest"}
    extras = project["optional-dependencies"]
    assert {"sweeps", "mcmc", "minari", "app", "offline-rl", "dev"} <= set(extras)
    assert "dynamax" not in {n for reqs in extras.values() for n in names(reqs)}
    dev = " ".join(extras["dev"])
    for extra in set(extras) - {"dev"}:
        assert extra in dev, f"[dev] does not pull [{extra}]"
    assert {"pytest", "playwright", "httpx"} <= names(extras["dev"])
