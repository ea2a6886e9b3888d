"""The memory estimate refuses what cannot fit and never what the paper ran: the state
layout is traced (no allocation), per method, and compared with the physical memory."""

from __future__ import annotations

import pytest

from prefekf import RunConfig
from prefekf.learning.config import ConfigError
from prefekf.experiments.memory import check_memory, estimate_memory, mlp_num_params, physical_memory

GB = 1e9


def test_parameter_count_is_the_reward_mlps():
    from prefekf.maths.reward_model import RewardMLP

    for obs_dim, hidden in ((17, (64, 64)), (4, (1024, 1024, 1024)), (3, (7,))):
        assert mlp_num_params(obs_dim, hidden) == RewardMLP(obs_dim=obs_dim, hidden=hidden).num_params


def test_physical_memory_is_known_here():
    assert physical_memory() is not None and physical_memory() > 1e8


@pytest.mark.parametrize("method, options", [
    ("ekf", {}), ("ensemble", {}), ("dropout", {}), ("laplace", {}), ("laplace", {"curvature": "dense"}), ("llmcmc", {}),
])
def test_the_defaults_are_never_refused_on_a_small_machine(method, options):
    config = RunConfig(dataset="walker2d-mixed", method=method, method_options=options)
    assert check_memory(config, 17, 50, available=int(2 * GB)) is None  # nothing traced: far below the memory


@pytest.mark.parametrize("method", ["ekf", "ensemble", "dropout"])
def test_the_papers_largest_scaling_networks_fit_in_16_gb(method):
    """scaling-params preset at paper scale: widths up to 1024, depth 3 (~2.1M parameters), M = 100."""
    config = RunConfig(dataset="walker2d-mixed", method=method, hidden=(1024, 1024, 1024), num_samples=100)
    est = check_memory(config, 17, 50, available=int(16 * GB))
    assert est is not None and est.num_params == 2_118_657 and est.total_bytes < 8 * GB


def test_the_estimate_is_per_method():
    big = dict(dataset="walker2d-mixed", hidden=(1024, 1024, 1024))
    ekf = estimate_memory(RunConfig(**big), 17, 50)
    assert ekf.state_bytes >= 4 * ekf.num_params * 200  # the basis A [P, d = 200]
    dense = estimate_memory(RunConfig(**big, method="laplace", method_options={"curvature": "dense"}), 17, 50)
    assert dense.state_bytes >= 4 * dense.num_params ** 2  # the [P, P] Cholesky factor of the full GGN
    with pytest.raises(ConfigError, match=r"laplace.*2,118,657 parameters.*needs about 17,9\d\d\.\d GB.*16\.0 GB of physical memory"):
        check_memory(RunConfig(**big, method="laplace", method_options={"curvature": "dense"}), 17, 50, available=int(16 * GB))


def test_before_the_data_the_estimate_is_a_lower_bound_and_never_fails_on_sizes():
    with pytest.raises(ConfigError, match=r"--hidden 100000000 \(method ekf\): the reward MLP has at least 300,000,001 parameters"):
        check_memory(RunConfig(dataset="synthetic", hidden=(100_000_000,)), available=int(64 * GB))
    # with one feature a 2-wide network has fewer than 13 parameters: left to the check with the data
    assert check_memory(RunConfig(dataset="synthetic", hidden=(2,), subspace_dim=13), available=1) is None
