"""Scoring passes: amortised scoring with one refresh group is exact scoring (every label
redraws all M from the current belief, so the weights are uniform); with more groups its
first pass equals exact scoring and later passes cost 1/R of a pass; baselines fall back
to exact scoring."""

import json

import numpy as np
import pytest

import prefekf
from prefekf.learning.config import RunConfig

# float32 scoring: these tests compare two ways of drawing the same models; bfloat16 rounding
# of parameters computed in a different order would hide that under 1e-5 noise (the bf16
# kernel has its own tests, tests/test_state_rewards.py)
BASE = dict(dataset="synthetic", segment_length=10, pool_size=600, test_size=200, num_samples=8, subspace_dim=20, budget=6,
            precision="float32")


_RESULTS: dict = {}


def _run(**kw):
    """A run of BASE with ``kw``. Runs are deterministic, so a config that several tests
    here run (the exact-scoring reference, the rolling refresh) runs once and they read its
    result (nothing mutates one)."""
    config = RunConfig(**{**BASE, **kw})
    key = json.dumps(config.to_dict(), sort_keys=True)
    if key not in _RESULTS:
        _RESULTS[key] = prefekf.run(config)
    return _RESULTS[key]


@pytest.mark.parametrize("acquisition", ["infogain", "random"])
def test_one_refresh_group_equals_exact_scoring(acquisition):
    exact = _run(acquisition=acquisition, scoring="exact")
    one = _run(acquisition=acquisition, scoring="amortised", refresh_groups=1)
    assert one.summary["timing"]["scoring"] == "amortised"
    assert [r["query_index"] for r in one.rows] == [r["query_index"] for r in exact.rows]
    # the same draws through two computation orders: equal up to float32 rounding (the
    # warm-up SGD at lr 3e-3 gives parameters of a few units, so rounding reaches ~3e-5)
    np.testing.assert_allclose(one.metric("test_loglik"), exact.metric("test_loglik"), rtol=0, atol=1e-4)
    assert all(r["scoring_ess"] == pytest.approx(8.0) for r in one.rows)


def test_rolling_refresh_starts_exact_then_costs_a_fraction_of_a_pass():
    exact = _run(scoring="exact")
    rolled = _run(scoring="amortised", refresh_groups=4)
    assert rolled.rows[0]["test_loglik"] == pytest.approx(exact.rows[0]["test_loglik"], abs=1e-4)
    assert rolled.rows[1]["query_index"] == exact.rows[1]["query_index"]  # chosen from the same first pass
    assert rolled.summary["timing"]["scoring_passes"] == pytest.approx(1 + 6 / 4)
    assert exact.summary["timing"]["scoring_passes"] == pytest.approx(7)
    ess = [r["scoring_ess"] for r in rolled.rows]
    assert ess[0] == pytest.approx(8.0) and all(1.0 <= e <= 8.0 + 1e-6 for e in ess)
    from prefekf.experiments.runner import config_record

    assert config_record(rolled.config, rolled.task, rolled.method)["resolved"]["refresh_groups"] == 4


@pytest.mark.parametrize(("m", "wanted", "groups"), [(100, 4, 4), (8, 3, 2), (6, 4, 3), (7, 4, 1), (5, 4, 1), (8, 16, 8)])
def test_refresh_groups_are_the_largest_divisor_of_m_not_above_the_setting(m, wanted, groups):
    from prefekf.learning.passes import refresh_group_count

    assert refresh_group_count(RunConfig(**{**BASE, "refresh_groups": wanted}), m) == groups


def test_a_prime_number_of_samples_scores_with_fresh_draws_every_label():
    exact, prime = _run(scoring="exact", num_samples=11), _run(num_samples=11)  # default amortised (10 groups): 1 group of 11
    assert [r["query_index"] for r in prime.rows] == [r["query_index"] for r in exact.rows]
    assert prime.summary["timing"]["scoring_passes"] == pytest.approx(7)


def test_methods_without_a_subspace_gaussian_score_exactly():
    res = prefekf.run(RunConfig(**{**{k: v for k, v in BASE.items() if k != "subspace_dim"}, "method": "dropout", "scoring": "amortised",
                                   "budget": 2, "method_options": {"update_steps": 5}}))
    assert res.summary["timing"]["scoring"] == "exact"


def test_the_methods_default_m_sets_the_groups_when_no_m_is_given():
    # num_samples unset in the config: M comes from the method (100 for the EKF)
    res = prefekf.run(RunConfig(**{**{k: v for k, v in BASE.items() if k != "num_samples"}, "budget": 1}))
    from prefekf.experiments.runner import config_record

    assert config_record(res.config, res.task, res.method)["resolved"]["refresh_groups"] == 10
    assert res.summary["timing"]["scoring_passes"] == pytest.approx(1 + 1 / 10)


@pytest.mark.slow
def test_a_refit_makes_amortised_scoring_redraw_every_model():
    """PreferenceEKF re-fitting every 2 labels changes its subspace: the pass after each
    re-fit redraws all M models from the new belief (uniform weights, ESS = M, a full pass
    counted), exactly the first pass of exact scoring on that belief — so with one refresh
    group the two scorings still choose the same queries."""
    refit = {"method.options.refit_every": 2, "method.options.refit_steps": 40}
    rolled = _run(scoring="amortised", refresh_groups=4, **refit)
    ess = [r["scoring_ess"] for r in rolled.rows]
    assert [e == pytest.approx(8.0) for e in ess] == [True, False, True, False, True, False, True]
    assert rolled.summary["timing"]["scoring_passes"] == pytest.approx(4 + 3 / 4)  # start + 3 redraws + 3 refreshes
    exact, one = _run(scoring="exact", **refit), _run(scoring="amortised", refresh_groups=1, **refit)
    assert [r["query_index"] for r in one.rows] == [r["query_index"] for r in exact.rows]
    np.testing.assert_allclose(one.metric("test_loglik"), exact.metric("test_loglik"), rtol=0, atol=1e-4)
    # without the redraw the stale models of the old subspace would be weighted instead
    plain = _run(scoring="amortised", refresh_groups=4)
    assert [r["scoring_ess"] == pytest.approx(8.0) for r in plain.rows][2] is False
