"""Runs on image data: the image defaults, refusals, a tiny end-to-end run (a few hundred
32-px frames, a tiny encoder), the frozen-backbone embeddings against a direct forward
pass, the filter touching the head only, the run directory, load_run and load_reward."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from pixel_kit import image_dataset, write_image_hdf5, write_vd4rl_shards

from prefekf.common.fields import ConfigError
from prefekf.data.datasets.images import frame_stack_rows
from prefekf.data.pairs import covered_rows
from prefekf.learning.config import RunConfig
from prefekf.learning.image_config import image_defaults
from prefekf.learning.image_task import pooled_task

TINY = dict(encoder_channels=(4, 8, 8), embed_dim=16, frame_stack=2, pretrain_steps=0, finetune_steps=10, hidden=(16, 16),
            budget=4, pool_size=200, test_size=60, warmup=12, segment_length=5, num_samples=10, subspace_dim=20,
            compile_cache=False)


def test_image_defaults_apply_to_settings_left_at_their_state_default():
    cfg = RunConfig(dataset="x")
    eff, applied = image_defaults(cfg, True)
    assert (eff.task.warmup, eff.task.segment_length, eff.model.hidden) == (150, 10, (256, 256))
    scale = {"scale_direction": True, "scale_layers": "last"}  # θ*'s output-scale direction (BENCHMARKS.md, "Pixels")
    assert eff.method.options == {"subspace": "random", "subspace_dim": 500, **scale}
    assert applied == {"warmup": 150, "segment_length": 10, "hidden": [256, 256], "subspace": "random", "subspace_dim": 500,
                       **scale, "option_defaults": "paper"}
    # the state data's re-fitting filter (option set refit20) was chosen without frames: frames keep the paper's
    assert cfg.method.method_config().refit_every == 20 and eff.method.method_config().refit_every == 0
    assert image_defaults(cfg, False) == (cfg, {})
    # a run directory's recorded defaults, exactly: one made before a default existed keeps its old value
    old = {"warmup": 150, "hidden": [256, 256], "subspace": "random"}
    eff_old, applied_old = image_defaults(cfg, True, old)
    assert applied_old == old and eff_old.model.hidden == (256, 256)
    assert (eff_old.task.segment_length, eff_old.method.options) == (50, {"subspace": "random"})
    kept, _ = image_defaults(RunConfig(dataset="x", warmup=20, subspace_dim=64, model="mlp"), True)
    assert (kept.task.warmup, kept.task.segment_length, kept.model.hidden, kept.method.options) == (20, 10, (64, 64), {"subspace_dim": 64})
    assert image_defaults(RunConfig(dataset="x", image_defaults=False), True)[1] == {}
    assert "scale_direction" not in image_defaults(RunConfig(dataset="x", method="dropout"), True)[0].method.options


@pytest.mark.parametrize("given", [{"scale_direction": False}, {"scale_layers": "all"}])
def test_the_output_scale_defaults_apply_together_or_not_at_all(given):
    """Either option given, neither image default applies: ``-o scale_direction=false``
    turns the direction off and ``-o scale_layers=all`` keeps the state default's off too."""
    eff, applied = image_defaults(RunConfig(dataset="x", method_options=given), True)
    assert eff.method.options == {**given, "subspace": "random", "subspace_dim": 500}
    assert not {"scale_direction", "scale_layers"} & set(applied)


@pytest.mark.parametrize("theta_star", [{"finetune_steps": 0}, {"head_fit": "warmup"}])
def test_the_output_scale_default_is_for_the_fine_tuned_head_only(theta_star):
    """Where θ* is the filter's own warm-up fit (no fine-tuning, as in the annotation app,
    or ``--head-fit warmup``) the output-scale direction stays off, as on state data."""
    eff, applied = image_defaults(RunConfig(dataset="x", **theta_star), True)
    assert eff.method.options == {"subspace": "random", "subspace_dim": 500}
    assert not {"scale_direction", "scale_layers"} & set(applied)


def test_the_annotation_app_on_frames_runs_without_the_output_scale_direction():
    from prefekf.app.records import image_annotation_config

    ds = image_dataset(n_traj=3, length=12, size=16)
    config = image_annotation_config(RunConfig(dataset="x"), ds)
    assert config.image.finetune_steps == 0 and config.task.warmup == 150
    assert config.method.options == {"subspace": "random", "subspace_dim": 500}


def test_a_record_of_image_defaults_from_before_the_output_scale_applies_none_of_it():
    """The table a sweep folder without a record of its image defaults gets
    (:func:`image_default_table`, legacy): every default of its time, not the ones added since."""
    from prefekf.learning.image_config import ADDED_IMAGE_DEFAULTS, image_default_table

    legacy = image_default_table(legacy=True)
    assert set(image_default_table()) - set(legacy) == set(ADDED_IMAGE_DEFAULTS) == {"scale_direction", "scale_layers",
                                                                                             "option_defaults"}
    eff, applied = image_defaults(RunConfig(dataset="x"), True, legacy)
    assert eff.method.options == {"subspace": "random", "subspace_dim": 500} and applied == legacy
    assert image_defaults(RunConfig(dataset="x"), True, image_default_table())[0] == image_defaults(RunConfig(dataset="x"), True)[0]
    assert "image" not in RunConfig().to_dict() and RunConfig(encoder="resnet18").to_dict()["image"]["encoder"] == "resnet18"


@pytest.mark.parametrize("method", ["laplace", "llmcmc"])
def test_laplace_and_llmcmc_refuse_image_data_in_one_line(tmp_path, method):
    from prefekf.experiments.runner import run

    path, _ = write_image_hdf5(tmp_path / "img.hdf5", n_traj=4, length=10, size=32)
    with pytest.raises(ConfigError, match=f"method={method}: not available on image data") as e:
        tiny = {k: v for k, v in TINY.items() if k not in ("subspace_dim", "num_samples")}
        run(RunConfig(dataset=str(path), method=method, **tiny), tmp_path / "run")
    assert "\n" not in str(e.value) and not (tmp_path / "run").exists()


@pytest.mark.parametrize("method", ["laplace", "llmcmc"])
def test_laplace_and_llmcmc_are_refused_before_image_data_are_loaded_or_rendered(tmp_path, monkeypatch, method):
    from prefekf.data.datasets import mujoco_pixels
    from prefekf.experiments import runner
    from testkit import cli, one_line_error

    def never(*a, **k):
        raise AssertionError("the data were loaded or rendered before the method was refused")

    monkeypatch.setattr(runner, "load_dataset", never)
    monkeypatch.setattr(mujoco_pixels, "generate_pixel_task", never)
    monkeypatch.setattr(mujoco_pixels, "load_pixel_task", never)
    folder, _ = write_vd4rl_shards(tmp_path / "vd4rl", n_traj=2, length=6, size=16)
    for dataset in ("halfcheetah-mixed-pixels", "Walker2d-Mixed-Pixels", str(folder)):
        with pytest.raises(ConfigError, match=f"method={method}: not available on image data") as e:
            runner.run(RunConfig(dataset=dataset, method=method), tmp_path / "run")
        assert "\n" not in str(e.value) and not (tmp_path / "run").exists()
    res = cli(["run", "--dataset", "halfcheetah-mixed-pixels", "--method", method, "--quiet", "--out", tmp_path / "r"])
    one_line_error(res, f"method={method}: not available on image data")
    assert not (tmp_path / "r").exists()
    # the sweep plans (and refuses) before it prepares any dataset; the app before its socket and store
    from prefekf.experiments.sweeps import execute

    monkeypatch.setattr(execute, "_prepare_dataset", never)
    res = cli(["sweep", "--tasks", "walker2d-mixed-pixels", "--methods", f"ekf,{method}", "--seeds", "0", "--quiet",
               "--out", tmp_path / "sw"])
    one_line_error(res, f"method={method}: not available on image data")
    assert not (tmp_path / "sw").exists()
    res = cli(["annotate", "--dataset", str(folder), "--method", method, "--store", tmp_path / "labels.sqlite", "--port", "0"])
    one_line_error(res, f"method={method}: not available on image data")
    assert not (tmp_path / "labels.sqlite").exists()


def test_conv_model_on_state_data_and_mlp_without_state_are_refused(tmp_path):
    from prefekf.data.datasets import make_synthetic
    from prefekf.experiments.image_runs import prepare_data_task

    with pytest.raises(ConfigError, match="model=conv"):
        prepare_data_task(RunConfig(dataset="synthetic", model="conv"), make_synthetic())
    with pytest.raises(ConfigError, match="model=mlp"):
        prepare_data_task(RunConfig(dataset="x", model="mlp"), image_dataset(n_traj=4, length=10, size=32))


def test_pooled_task_rows_hold_segment_means():
    from prefekf.data.pairs import Normalizer, QuerySet
    from prefekf.learning.task import Task

    ds = image_dataset(n_traj=2, length=6, size=8)
    e = np.arange(12 * 2, dtype=np.float32).reshape(12, 2)
    qs = QuerySet(np.array([0]), np.array([3]), np.array([6]), np.array([3]), np.array([0]), np.array([1]))
    task = Task(ds, "segments", 3, Normalizer(np.zeros(2), np.ones(2)), e, qs, np.ones(1), qs, np.ones(1), qs, np.ones(1), 0.0,
                np.arange(2), np.arange(2))
    pooled = pooled_task(task)
    assert pooled.max_len == 1 and pooled.pool.a_len.tolist() == [1]
    np.testing.assert_allclose(pooled.states[0], e[0:3].mean(0))
    np.testing.assert_allclose(pooled.states[6], e[6:9].mean(0))


@pytest.fixture(scope="module")
def ekf_run(tmp_path_factory):
    from prefekf.experiments.runner import run

    root = tmp_path_factory.mktemp("pix")
    path, _ = write_image_hdf5(root / "img.hdf5", n_traj=12, length=40, size=32)
    return run(RunConfig(dataset=str(path), **TINY), root / "run"), root


@pytest.mark.slow
def test_tiny_end_to_end_pixel_run(ekf_run):
    res, root = ekf_run
    rows = res.rows
    assert len(rows) == TINY["budget"] + 1 and all(np.isfinite(r["test_loglik"]) for r in rows)
    assert res.summary["reward_quality"]["epic"] is None  # no simulator state in the file
    assert res.summary["reward_quality"]["segment_return_pearson"] is not None
    assert (root / "run" / "encoder.npz").is_file()
    import json

    cfg = json.loads((root / "run" / "config.json").read_text())
    assert cfg["task"]["warmup"] == 12 and cfg["resolved"]["image"]["model"] == "conv"
    assert cfg["resolved"]["method"]["subspace"] == "random" and cfg["image"]["frame_stack"] == 2


@pytest.mark.slow
def test_embedding_cache_equals_a_direct_forward_pass(ekf_run):
    res, _ = ekf_run
    task, info = res.task, res.task.image
    rows = covered_rows(task.dataset.num_states, [task.test])[:50]
    stacks = frame_stack_rows(task.dataset, rows, info.model.encoder.frame_stack)
    frames = task.dataset.frames.read(stacks.reshape(-1)).reshape(*stacks.shape, 32, 32, 3)
    x = jnp.asarray(np.concatenate(list(np.moveaxis(frames, 1, 0)), axis=-1))  # oldest frame's channels first
    direct = info.model.encoder.apply({k: jnp.asarray(v) for k, v in info.encoder_params.items()}, x)
    np.testing.assert_allclose(task.states[rows], direct, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_the_filter_touches_the_head_only(ekf_run):
    res, root = ekf_run
    info = res.task.image
    before = {k: v.copy() for k, v in info.encoder_params.items()}
    state = res.state
    assert state.basis.shape == (res.model.num_params, TINY["subspace_dim"]) and res.model.obs_dim == 16
    assert res.model.num_params == info.model.head.num_params
    step = jax.jit(res.method.update)
    pair = res.task.pool_pair(3)
    for i in range(3):
        state, _ = step(jax.random.key(i), state, pair)
    assert all(np.array_equal(before[k], info.encoder_params[k]) for k in before)
    with np.load(root / "run" / "encoder.npz") as f:
        assert all(np.array_equal(f[f"encoder/{k}"], before[k]) for k in before)
    np.testing.assert_array_equal(res.task.image.theta_star, np.asarray(res.model.fitted))


@pytest.mark.slow
def test_head_fit_warmup_keeps_the_fine_tuned_backbone_and_fits_its_own_head(ekf_run):
    """``--head-fit warmup``: the same fine-tuned backbone (the fine-tuning cache is shared,
    the embeddings are equal), but θ* comes from the filter's own warm-up SGD on the
    embedded warm-up pairs instead of the fine-tuned head (the default)."""
    import json

    from prefekf.experiments.runner import run

    res, root = ekf_run
    own = run(RunConfig(dataset=str(root / "img.hdf5"), head_fit="warmup", **TINY), root / "run-warmup")
    assert own.task.image.theta_star is None and own.model.fitted is None
    assert own.task.image.record["finetune_cached"] is True  # the first run's fine-tuning, reused
    np.testing.assert_array_equal(own.task.states, res.task.states)
    np.testing.assert_array_equal(np.asarray(res.state.offset), res.task.image.theta_star)
    assert not np.allclose(np.asarray(own.state.offset), res.task.image.theta_star)
    assert np.all(np.isfinite([r["test_loglik"] for r in own.rows]))
    cfg = json.loads((root / "run-warmup" / "config.json").read_text())
    assert cfg["image"]["head_fit"] == "warmup" and cfg["resolved"]["image"]["head_fit"] == "warmup"
    assert json.loads((root / "run" / "config.json").read_text())["resolved"]["image"]["head_fit"] == "finetuned"


@pytest.mark.slow
def test_a_run_resumes_and_loads_with_the_image_defaults_it_recorded(ekf_run, tmp_path):
    """A pixel run resumes and loads with the image defaults its config.json recorded, not
    with today's: one recorded without the ``subspace`` default (as if made before it
    existed) goes on in the state default's SVD subspace — its rows equal an uninterrupted
    run given ``subspace=svd`` — and load_run gives it that config."""
    import json

    from prefekf.experiments.runner import load_run, run
    from prefekf.experiments.rundir import run_status

    res, root = ekf_run
    cfg = RunConfig(dataset=str(root / "img.hdf5"), **TINY)
    assert res.config.method.options["subspace"] == "random"  # today's image default
    svd = cfg.replace(**{"method.options.subspace": "svd"})
    full = run(svd, tmp_path / "full")

    class Stop(Exception):
        pass

    def stop_after_one(row):
        if row["step"] == 1:
            raise Stop

    with pytest.raises(Stop):
        run(svd, tmp_path / "cut", on_step=stop_after_one)
    record_path = tmp_path / "cut" / "config.json"
    record = json.loads(record_path.read_text())
    record["method"]["options"].pop("subspace")  # the command did not name it; no default was applied then
    assert "subspace" not in record["resolved"]["image"]["defaults_applied"]
    record_path.write_text(json.dumps(record))
    assert run_status(tmp_path / "cut") == "failed"
    resumed = run(cfg, tmp_path / "cut", resume=True)
    keep = lambda rows: [(r["step"], r["query_index"], r["test_loglik"]) for r in rows]  # noqa: E731
    assert keep(resumed.rows) == keep(full.rows)
    assert resumed.config.method.options.get("subspace", "svd") == "svd"
    assert load_run(tmp_path / "cut").config.method.options.get("subspace", "svd") == "svd"
    assert load_run(root / "run").config.method.options["subspace"] == "random"
    # a sweep folder made before the output-scale default hands its runs the table of that time
    from prefekf.learning.image_config import image_default_table

    assert res.config.method.options["scale_direction"] is True and res.config.method.options["scale_layers"] == "last"
    legacy = run(cfg, tmp_path / "legacy", image_defaults=image_default_table(legacy=True))
    assert "scale_direction" not in legacy.config.method.options and legacy.config.method.options["subspace"] == "random"
    applied = json.loads((tmp_path / "legacy" / "config.json").read_text())["resolved"]["image"]["defaults_applied"]
    assert "scale_direction" not in applied and "scale_direction" not in load_run(tmp_path / "legacy").config.method.options
    assert legacy.rows[-1]["test_loglik"] != res.rows[-1]["test_loglik"]  # the direction changes what the filter learns


@pytest.mark.slow
def test_load_run_and_load_reward_take_frames(ekf_run):
    from prefekf.experiments.runner import load_run
    from prefekf.offline_rl.learned_reward import load_reward

    res, root = ekf_run
    loaded = load_run(root / "run")
    assert loaded.config.task.warmup == 12 and loaded.frame_reward is not None
    frames = res.task.dataset.frames.read(np.arange(40))
    mean, std = load_reward(root / "run")(frames)
    want = res.frame_reward(frames)
    np.testing.assert_allclose(mean, want[0], rtol=1e-5, atol=1e-6)
    assert mean.shape == (40,) and std.shape == (40,)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ensemble", "dropout"])
def test_baselines_run_on_image_data(tmp_path, method):
    from prefekf.experiments.runner import run

    path, _ = write_image_hdf5(tmp_path / "img.hdf5", n_traj=8, length=30, size=32)
    opts = {"warmup_steps": 20, "update_steps": 5}
    tiny = {k: v for k, v in TINY.items() if k not in ("subspace_dim", "num_samples")}
    res = run(RunConfig(dataset=str(path), method=method, method_options=opts, **{**tiny, "budget": 2}))
    assert np.isfinite(res.final["test_loglik"]) and res.model.fitted is not None


@pytest.mark.slow
def test_frame_rewards_relabel_a_state_twin_step_by_step(ekf_run, monkeypatch):
    from prefekf.offline_rl import relabel
    from prefekf.offline_rl.learned_reward import load_reward

    res, root = ekf_run
    ds = res.task.dataset
    monkeypatch.setattr(relabel, "load_dataset", lambda name, seed=0: ds)
    reward = load_reward(root / "run")
    mean, _ = relabel.frame_rewards(reward, "twin", 0, ds.num_states, where="dataset twin")
    want = reward(ds.frames.read(np.arange(ds.num_states)), ds.starts)[0]
    np.testing.assert_allclose(mean, want, rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match="frames for"):
        relabel.frame_rewards(reward, "twin", 0, ds.num_states + 1, where="dataset twin")


def test_relabelling_refuses_image_data_without_a_state_twin(tmp_path):
    from prefekf.data.datasets import DatasetError
    from prefekf.offline_rl.relabel import resolve_dataset
    from pixel_kit import write_npz_episodes

    folder, _ = write_vd4rl_shards(tmp_path / "84px", n_traj=2, length=6, size=16)
    npz, _ = write_npz_episodes(tmp_path / "npz", n_traj=2, length=6, size=16)
    path, _ = write_image_hdf5(tmp_path / "img.hdf5", n_traj=2, length=6, size=16)
    for where, kind in ((folder, "vd4rl_hdf5"), (npz, "vd4rl_npz"), (path, "image_hdf5")):
        with pytest.raises(DatasetError) as e:
            resolve_dataset(str(where))
        assert str(e.value) == (f"--dataset {where}: a {kind} dataset; offline RL and relabelling need a D4RL-schema .hdf5 "
                                "file or a built-in task name")  # quoted in docs/pixels.md


@pytest.mark.slow
def test_label_of_a_run_on_an_image_file_is_one_line(ekf_run, tmp_path):
    from testkit import cli, one_line_error

    _, root = ekf_run
    res = cli(["label", root / "run", "--out", tmp_path / "out.hdf5"])
    one_line_error(res, "offline RL and relabelling need a D4RL-schema")
    assert "image_hdf5" in res.output and not (tmp_path / "out.hdf5").exists()
