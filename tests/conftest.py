"""Session fixtures shared by all tests; the builders live in ``testkit``."""

from __future__ import annotations

import pytest

from prefekf.data.datasets import make_synthetic


@pytest.fixture(scope="session")
def synth():
    return make_synthetic(seed=0)
