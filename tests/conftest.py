import os

import numpy as np
import pytest

from panocal.testing import FIXTURES, SHARED  # noqa: F401  (the test data)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", help="run tests that need real devices")
    parser.addoption("--run-slow", action="store_true", help="run slow tests even when CI is set")


def pytest_collection_modifyitems(config, items):
    skip_hw = pytest.mark.skip(reason="needs real hardware (run with --hardware)")
    skip_slow = pytest.mark.skip(reason="slow; skipped in CI (a faster test covers the same code; --run-slow runs it)")
    in_ci = bool(os.environ.get("CI")) and not config.getoption("--run-slow")
    for item in items:
        if "hardware" in item.keywords and not config.getoption("--hardware"):
            item.add_marker(skip_hw)
        if "slow" in item.keywords and in_ci:
            item.add_marker(skip_slow)
