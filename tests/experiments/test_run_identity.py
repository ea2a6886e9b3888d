"""Settings added after runs and stores existed rename no run, refuse no store, and leave
old records running as they ran (``option_defaults``: a record without it ran with the
paper's options).

The reference is the published B = 60 sweep (docs/results/sweep.json, planned before the
EPIG and option-defaults settings existed): resuming its folder today must plan the same
run ids, which is what lets a resumed sweep skip its finished runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prefekf.app.binding import check_store_meta, claim_store
from prefekf.app.store import AnswerStore, StoreError
from prefekf.experiments.sweeps.recorded import with_recorded_defaults
from prefekf.experiments.sweeps.plan import plan
from prefekf.experiments.sweeps.spec import SweepSpec
from prefekf.learning.config import ADDED_SETTINGS, RunConfig, config_from_dict

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


@pytest.mark.parametrize("record", ["sweep.json", "refit20/sweep.json"])
def test_a_published_sweep_folder_resumes_with_its_recorded_run_ids(record, tmp_path):
    recorded = json.loads((RESULTS / record).read_text())
    (tmp_path / "sweep.json").write_text(json.dumps(recorded))
    spec = dict(recorded["spec"])
    spec["tasks"] = [t for t in spec["tasks"] if not t.startswith("/")]  # SOAR paths of that machine
    resumed = with_recorded_defaults(SweepSpec(**spec), tmp_path)
    assert resumed.base["option_defaults"] == "paper"
    planned = {p.run_id for p in plan(resumed)}
    assert planned and planned <= {r["run_id"] for r in recorded["runs"]}
    assert {p.config.acquisition.selection for p in plan(resumed)} == {"argmax"}  # as those runs were made
    today = {p.run_id for p in plan(SweepSpec(**spec))}  # a new folder: PreferenceEKF's power selection
    assert {i for i in today if "/ekf_" not in i} == {i for i in planned if "/ekf_" not in i}  # the baselines: the same runs
    assert not {i for i in today if "/ekf_infogain" in i} & planned  # the EKF's active runs: other runs, other ids
    refit = SweepSpec(**{**spec, "base": {**spec["base"], "option_defaults": "refit", "selection": "argmax",
                                          "selection_power": 1.0}})
    fresh = {p.run_id for p in plan(refit) if "/ekf_" in p.run_id}
    assert fresh and not fresh & planned  # the re-fitting filter: other runs, other ids
    assert {p.run_id for p in plan(refit) if "/ekf_" not in p.run_id} <= planned  # the baselines: the same runs


@pytest.mark.parametrize("spec_file,record", [("sweep-b60.json", "sweep.json"), ("refit20/sweep-refit20.json", "refit20/sweep.json"),
                                              ("b60-power-refit/sweep-ekf.json", "b60-power-refit/ekf/sweep.json")])
def test_a_published_spec_file_plans_its_folders_runs_with_todays_defaults(spec_file, record):
    """The spec files in docs/results pin what changed since their runs were made (the
    selection rule, the option defaults), so a fresh sweep of one plans the published runs."""
    from prefekf.experiments.sweeps.spec import load_spec_file

    spec = {k: v for k, v in load_spec_file(RESULTS / spec_file).items() if k != "_source"}
    spec["tasks"] = [t for t in spec["tasks"] if not t.startswith("../")]  # SOAR paths of that machine
    recorded = {r["run_id"] for r in json.loads((RESULTS / record).read_text())["runs"]}
    planned = {p.run_id for p in plan(SweepSpec(**spec))}
    assert planned and planned <= recorded


def test_a_sweep_folder_made_with_the_refit_defaults_resumes_with_them(tmp_path):
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "x", "option_defaults": "refit"}))
    resumed = with_recorded_defaults(SweepSpec(tasks=("synthetic",)), tmp_path)
    assert resumed.base["option_defaults"] == "refit"
    chosen = SweepSpec(tasks=("synthetic",), base={"option_defaults": "paper"})
    assert with_recorded_defaults(chosen, tmp_path).base == chosen.base  # a spec that chooses keeps its choice


def test_a_sweep_folder_made_before_the_refit20_default_keeps_the_fixed_subspace(tmp_path):
    """The EKF's re-fit every 20 labels (option set ``refit20``) is the default since
    2026-12-25: a folder that recorded ``paper`` (or nothing) plans its EKF runs with the
    fixed subspace (other ids than a folder made now, whose EKF re-fits); the baselines'
    runs are the same in both."""
    spec = SweepSpec(tasks=("synthetic",), methods=("ekf", "dropout"))
    fresh = plan(spec)
    assert {p.config.method.method_config().refit_every for p in fresh if p.config.method.name == "ekf"} == {20}
    for record in ({"name": "x", "option_defaults": "paper"}, {"name": "x"}):
        (tmp_path / "sweep.json").write_text(json.dumps(record))
        old = plan(with_recorded_defaults(spec, tmp_path))
        assert {p.config.method.method_config().refit_every for p in old if p.config.method.name == "ekf"} == {0}
        assert {p.run_id for p in old if "/dropout_" in p.run_id} == {p.run_id for p in fresh if "/dropout_" in p.run_id}
        assert not {p.run_id for p in old if "/ekf_" in p.run_id} & {p.run_id for p in fresh if "/ekf_" in p.run_id}


def test_a_sweep_folder_resumes_with_the_selection_rules_it_recorded(tmp_path):
    spec = SweepSpec(tasks=("synthetic",), methods=("ekf", "dropout"))
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "x"}))  # made before the methods had their own
    old = with_recorded_defaults(spec, tmp_path)
    assert {(p.config.acquisition.selection, p.config.acquisition.selection_power) for p in plan(old)} == {("argmax", 1.0)}
    made_today_record = {"name": "x", "option_defaults": RunConfig().method.option_defaults}
    (tmp_path / "sweep.json").write_text(json.dumps({**made_today_record, "selection_defaults": {"ekf": ["power", 2.0]}}))
    made_today = {(p.config.method.name, p.config.acquisition.selection, p.config.acquisition.selection_power)
                  for p in plan(with_recorded_defaults(spec, tmp_path))}
    assert made_today == {("ekf", "power", 2.0), ("dropout", "argmax", 1.0)}
    assert {p.run_id for p in plan(with_recorded_defaults(spec, tmp_path))} == {p.run_id for p in plan(spec)}
    (tmp_path / "sweep.json").write_text(json.dumps({**made_today_record, "selection_defaults": {"dropout": ["argmax", 1.0]}}))
    extended = {(p.config.method.name, p.config.acquisition.selection) for p in plan(with_recorded_defaults(spec, tmp_path))}
    assert extended == {("ekf", "power"), ("dropout", "argmax")}  # a method added to a folder since: today's default
    chosen = SweepSpec(tasks=("synthetic",), base={"selection": "argmax"})
    resumed = with_recorded_defaults(chosen, tmp_path)
    assert {p.config.acquisition.selection for p in plan(resumed)} == {"argmax"}  # a spec that chooses keeps its choice


def test_each_method_has_its_own_selection_and_an_old_record_keeps_argmax():
    ekf, dropout = RunConfig(), RunConfig(method="dropout")
    assert (ekf.acquisition.selection, ekf.acquisition.selection_power) == ("power", 2.0)
    assert (dropout.acquisition.selection, dropout.acquisition.selection_power) == ("argmax", 1.0)
    assert ekf.replace(method="dropout") == dropout and dropout.replace(method="ekf") == ekf  # the new method's own
    chosen = RunConfig(selection="argmax")
    assert chosen.replace(method="dropout").acquisition.selection == "argmax"  # a given rule is kept
    assert RunConfig(method="dropout", selection="power").acquisition.selection_power == 1.0
    old = ekf.to_dict()
    del old["acquisition"]["selection"], old["acquisition"]["selection_power"]  # a record from before --selection
    assert config_from_dict(old) == RunConfig(selection="argmax", selection_power=1.0)
    assert config_from_dict(ekf.to_dict()) == ekf  # a record made today keeps its rule
    assert ekf.identity()["acquisition"]["selection"] == "power"  # and it names the run


def test_a_recorded_config_without_option_defaults_runs_the_papers_filter():
    assert RunConfig().method.option_defaults == "refit20"  # the default since 2026-12-25
    today = RunConfig().method.method_config()
    assert (today.refit_every, today.refit_steps, today.refit_start) == (20, 2000, "init")
    new = RunConfig(option_defaults="refit")
    ekf = new.method.method_config()
    assert (ekf.refit_every, ekf.refit_steps, ekf.refit_start) == (10, 300, "mean")
    old = new.to_dict()
    del old["method"]["option_defaults"]  # as a record from before the setting
    legacy = config_from_dict(old).method.method_config()
    assert (legacy.refit_every, legacy.refit_steps, legacy.refit_start) == (0, 2000, "init")
    assert config_from_dict(old) == RunConfig(option_defaults="paper")
    assert config_from_dict(new.to_dict()) == new  # a record made today keeps its value
    given = RunConfig(option_defaults="paper", method_options={"refit_every": 5}).method.method_config()
    assert (given.refit_every, given.refit_steps) == (5, 2000)  # given options win over either set


def test_an_added_setting_at_its_legacy_value_leaves_the_identity_unchanged():
    config = RunConfig()
    identity = config.identity()
    assert "epig_targets" not in identity["acquisition"] and "epig_estimator" not in identity["acquisition"]
    assert set(config.to_dict()["acquisition"]) - set(identity["acquisition"]) == {"epig_targets", "epig_estimator"}
    changed = config.replace(epig_targets=64).identity()
    assert changed["acquisition"]["epig_targets"] == 64  # a changed value still names the run


def _meta(record: dict) -> tuple[dict[str, str], dict[str, str]]:
    meta = {"config": json.dumps(record, sort_keys=True), "dataset_fingerprint": "f" * 64, "dataset": "d",
            "shared_posterior": "0"}
    return meta, dict(meta)


@pytest.mark.parametrize("spelling", ["before the settings existed", "written with their legacy values"])
def test_a_store_bound_before_or_after_a_setting_was_added_still_opens(tmp_path, spelling):
    config = RunConfig(option_defaults="paper")  # what such a store was made with
    record = config.to_dict()
    record.pop("runtime", None)
    if spelling == "before the settings existed":
        for path in ADDED_SETTINGS:
            record[path[0]].pop(path[1])
    meta, expected = _meta(record)
    check_store_meta(tmp_path / "labels.sqlite", meta, expected, config)  # no refusal


def test_a_store_made_with_another_value_of_an_added_setting_is_refused(tmp_path):
    record = RunConfig().replace(epig_targets=64).to_dict()
    record.pop("runtime", None)
    meta, expected = _meta(record)
    with pytest.raises(StoreError, match="epig"):
        check_store_meta(tmp_path / "labels.sqlite", meta, expected, RunConfig())


def _store(path, config: RunConfig) -> None:
    record = config.to_dict()
    record.pop("runtime", None)
    if config.method.option_defaults == "paper":
        del record["method"]["option_defaults"]  # as a store made before the setting existed
    del record["task"]["features"]  # made before the input features existed
    meta, _ = _meta(record)
    AnswerStore.claim(path).open(meta).close()


def test_an_old_store_continues_with_the_papers_options_unless_they_are_chosen(tmp_path):
    path = tmp_path / "labels.sqlite"
    _store(path, RunConfig(option_defaults="paper"))
    expected_of = lambda c: _meta({})[1]  # noqa: E731  (the config part is compared from the config)
    refit = RunConfig(option_defaults="refit")
    claim, config = claim_store(path, expected_of, refit, adopt_option_defaults=True)
    claim.release()
    assert config == RunConfig(option_defaults="paper")
    claim, config = claim_store(path, expected_of, RunConfig(), adopt_option_defaults=True)  # today's default: refit20
    claim.release()
    assert config == RunConfig(option_defaults="paper") and config.method.method_config().refit_every == 0
    with pytest.raises(StoreError, match="option-defaults"):
        claim_store(path, expected_of, refit, adopt_option_defaults=False)  # chosen explicitly: refused
    path2 = tmp_path / "new.sqlite"
    _store(path2, refit)
    claim, config = claim_store(path2, expected_of, RunConfig(), adopt_option_defaults=True)
    claim.release()
    assert config == refit  # a store made with the re-fit goes on with it


def test_an_old_store_continues_with_argmax_unless_the_rule_is_chosen(tmp_path):
    path = tmp_path / "labels.sqlite"
    legacy = RunConfig(selection="argmax", selection_power=1.0)
    record = legacy.to_dict()
    record.pop("runtime", None)
    del record["acquisition"]["selection"], record["acquisition"]["selection_power"]  # made before --selection
    meta, _ = _meta(record)
    AnswerStore.claim(path).open(meta).close()
    expected_of = lambda c: _meta({})[1]  # noqa: E731
    claim, config = claim_store(path, expected_of, RunConfig(), adopt_selection=True)
    claim.release()
    assert config == legacy  # the EKF's new default does not change a store's queries
    with pytest.raises(StoreError, match="selection"):
        claim_store(path, expected_of, RunConfig(), adopt_selection=False)  # chosen explicitly: refused


def test_a_sweep_folder_without_a_record_of_its_image_defaults_runs_with_the_old_ones(tmp_path, monkeypatch):
    """A sweep folder made before the output-scale image default (its sweep.json records no
    ``image_defaults``) hands its runs the table of that time, and records it, so a later
    resume does too; a new folder hands today's."""
    from prefekf.experiments import runner
    from prefekf.experiments.sweeps.execute import run_sweep
    from prefekf.learning.image_config import image_default_table

    seen = []

    class Done:
        final = {"test_loglik": -0.5}

    def fake_run(config, out_dir, *, resume=False, image_defaults=None):
        seen.append(image_defaults)
        return Done()

    monkeypatch.setattr(runner, "run", fake_run)
    spec = SweepSpec(tasks=("synthetic",), methods=("ekf",), include_random=False)
    old = tmp_path / "old"
    old.mkdir()
    (old / "sweep.json").write_text(json.dumps({"name": "x", "spec": spec.to_dict()}))
    run_sweep(spec, old, backend="serial", show_progress=False)
    assert seen == [image_default_table(legacy=True)]
    assert json.loads((old / "sweep.json").read_text())["image_defaults"] == image_default_table(legacy=True)
    seen.clear()
    run_sweep(spec, tmp_path / "new", backend="serial", show_progress=False)
    assert seen == [image_default_table()] and "scale_direction" in seen[0]


def test_the_input_features_rename_only_the_builtin_maze_runs():
    # auto is the observation itself on every task but the built-in mazes: their ids, and the
    # stores bound to them, stay as they were before the setting
    for dataset in ("halfcheetah-mixed", "default", "synthetic", "/data/hopper-medium.hdf5"):
        assert "features" not in RunConfig(dataset=dataset).identity()["task"]
        assert "features" not in RunConfig(dataset=dataset, features="observation").identity()["task"]
    assert RunConfig(dataset="maze2d-umaze").identity()["task"]["features"] == "auto"
    old = RunConfig(dataset="maze2d-umaze").to_dict()
    del old["task"]["features"]  # a maze run recorded before the setting fed the observation itself
    assert config_from_dict(old).task.features == "observation"
