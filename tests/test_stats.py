"""Statistics against SciPy and hand-computed cases: bootstrap CIs, the one-sided
bootstrap test, Cohen's d, normalised AUC."""

import math

import numpy as np
import pytest
import scipy.stats

from prefekf.maths.evaluation.stats import bootstrap_ci, cohens_d, effect_size_label, normalized_auc, one_sided_bootstrap_test


def test_bootstrap_ci_matches_scipy_percentile():
    x = np.random.default_rng(3).gamma(2.0, 1.5, size=40)  # skewed: percentile CI is asymmetric
    ours = bootstrap_ci(x, n_resamples=20000, seed=1)
    ref = scipy.stats.bootstrap((x,), np.mean, method="percentile", n_resamples=20000, rng=np.random.default_rng(2))
    se = x.std(ddof=1) / math.sqrt(x.size)
    assert float(ours.mean) == pytest.approx(x.mean())
    assert float(ours.se) == pytest.approx(se)
    # Monte-Carlo error of a 2.5 % quantile from 20000 resamples is ≈ 0.02 se per estimate.
    assert float(ours.low) == pytest.approx(ref.confidence_interval.low, abs=0.12 * se)
    assert float(ours.high) == pytest.approx(ref.confidence_interval.high, abs=0.12 * se)
    assert float(ours.high) - float(x.mean()) > float(x.mean()) - float(ours.low)  # right skew shows


def test_bootstrap_ci_per_step_columns_and_nan():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4)) + np.arange(4)
    ci = bootstrap_ci(x, n_resamples=5000, seed=0)
    assert ci.mean.shape == ci.low.shape == ci.high.shape == ci.se.shape == (4,)
    for j in range(4):
        col = bootstrap_ci(x[:, j], n_resamples=5000, seed=0)
        se = x[:, j].std(ddof=1) / math.sqrt(30)
        assert float(col.mean) == pytest.approx(ci.mean[j])
        assert ci.low[j] == pytest.approx(float(col.low), abs=0.15 * se)
    assert np.all(ci.low < ci.mean) and np.all(ci.mean < ci.high)
    x[0, 2] = np.nan  # a missing value is dropped from its column only
    ci2 = bootstrap_ci(x, n_resamples=2000, seed=0)
    assert ci2.n.tolist() == [30, 30, 29, 30]
    assert ci2.mean[2] == pytest.approx(np.nanmean(x[:, 2]))
    one = bootstrap_ci(np.array([[1.0, np.nan]]))
    assert one.mean[0] == one.low[0] == one.high[0] == 1.0 and math.isnan(one.se[0]) and math.isnan(one.mean[1])


def test_bootstrap_ci_seeded():
    x = np.arange(10.0)
    assert bootstrap_ci(x, seed=5) == bootstrap_ci(x, seed=5)
    assert bootstrap_ci(x, seed=5).low != bootstrap_ci(x, seed=6).low
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci(x, confidence=1.5)


def test_one_sided_test_identical_groups_p_half():
    x = np.random.default_rng(1).normal(size=50)
    t = one_sided_bootstrap_test(x, x.copy(), n_resamples=20000, seed=0)
    assert t.mean_diff == 0.0 and t.cohens_d == 0.0 and t.effect_size == "negligible"
    assert t.p_value == pytest.approx(0.5, abs=0.02)
    assert t.lower < 0.0


def test_one_sided_test_separated_groups():
    rng = np.random.default_rng(2)
    a, b = rng.normal(1.0, 0.1, size=12), rng.normal(0.0, 0.1, size=12)
    t = one_sided_bootstrap_test(a, b, n_resamples=10000, seed=0)
    assert t.p_value < 1e-3 and t.effect_size == "large" and t.cohens_d > 5
    assert 0.8 < t.lower < t.mean_diff
    rev = one_sided_bootstrap_test(b, a, n_resamples=10000, seed=0)  # H1 in the wrong direction
    assert rev.p_value > 0.999 and rev.cohens_d == pytest.approx(-t.cohens_d)


def test_one_sided_test_calibrated_under_null():
    """Under H0 (same distribution) p is roughly uniform: P(p < 0.1) ≈ 0.1."""
    rng = np.random.default_rng(7)
    ps = [one_sided_bootstrap_test(rng.normal(size=15), rng.normal(size=15), n_resamples=1000, seed=i).p_value for i in range(200)]
    assert 0.04 < np.mean(np.asarray(ps) < 0.1) < 0.18


def test_one_sided_lower_bound_matches_shifted_normal_theory():
    rng = np.random.default_rng(4)
    a, b = rng.normal(0.5, 1.0, size=400), rng.normal(0.0, 1.0, size=400)
    t = one_sided_bootstrap_test(a, b, n_resamples=20000, seed=0)
    se = math.sqrt(a.var(ddof=1) / a.size + b.var(ddof=1) / b.size)
    assert t.lower == pytest.approx(t.mean_diff - 1.645 * se, abs=0.1 * se)
    assert t.p_value == pytest.approx(scipy.stats.norm.sf(t.mean_diff / se), abs=0.01)


def test_cohens_d_hand_computed():
    a, b = np.array([2.0, 4.0, 6.0]), np.array([1.0, 2.0, 3.0])
    # means 4 and 2; variances 4 and 1; pooled sd = sqrt((2·4 + 2·1) / 4) = sqrt(2.5)
    assert cohens_d(a, b) == pytest.approx(2.0 / math.sqrt(2.5))
    assert cohens_d(b, a) == pytest.approx(-2.0 / math.sqrt(2.5))
    assert cohens_d(np.ones(3), np.ones(3)) == 0.0
    assert cohens_d(np.ones(3) * 2, np.ones(3)) == math.inf


@pytest.mark.parametrize("d, label", [(0.0, "negligible"), (0.19, "negligible"), (-0.3, "small"), (0.5, "medium"),
                                      (0.79, "medium"), (0.8, "large"), (-4.9, "large")])
def test_effect_size_label(d, label):
    assert effect_size_label(d) == label


def test_normalized_auc_hand_computed():
    assert normalized_auc([0.0, 1.0, 2.0]) == pytest.approx(1.0)          # area 2 over length 2
    assert normalized_auc([1.0, 1.0, 1.0, 3.0]) == pytest.approx(4.0 / 3)  # 1 + 1 + 2 over 3
    assert normalized_auc([-0.7, -0.5]) == pytest.approx(-0.6)
    assert normalized_auc([0.25]) == pytest.approx(0.25)
    np.testing.assert_allclose(normalized_auc(np.array([[0.0, 1.0, 2.0], [3.0, 3.0, 3.0]])), [1.0, 3.0])
    y = np.random.default_rng(0).normal(size=11)
    assert normalized_auc(y) == pytest.approx(np.trapezoid(y, dx=1.0) / 10)
