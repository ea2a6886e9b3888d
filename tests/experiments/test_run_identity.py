"""Settings added after runs and stores existed rename no run and refuse no store.

The reference is the published B = 60 sweep (docs/results/sweep.json, planned before the
EPIG settings existed): planning its spec today must give the same run ids, which is what
lets ``prefekf sweep --resume`` skip its finished runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from prefekf.app.binding import check_store_meta
from prefekf.app.store import StoreError
from prefekf.experiments.sweeps.plan import plan
from prefekf.experiments.sweeps.spec import SweepSpec
from prefekf.learning.config import ADDED_SETTINGS, RunConfig

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "results"


@pytest.mark.parametrize("record", ["sweep.json", "refit20/sweep.json"])
def test_the_published_sweeps_plan_to_their_recorded_run_ids(record):
    recorded = json.loads((RESULTS / record).read_text())
    spec = dict(recorded["spec"])
    spec["tasks"] = [t for t in spec["tasks"] if not t.startswith("/")]  # SOAR paths of that machine
    planned = {p.run_id for p in plan(SweepSpec(**spec))}
    assert planned and planned <= {r["run_id"] for r in recorded["runs"]}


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
    config = RunConfig()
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
