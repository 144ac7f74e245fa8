"""Shared test setup: float64 before any array exists, and config -> oracle glue."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))  # so tests can import the oracle module


def oracle_kwargs(cfg):
    """Keyword arguments of tests/oracle.py's oracle_episode for an ExperimentConfig."""
    from oracle import kwargs_from_config

    return kwargs_from_config(cfg)


#: Parametrized cases that run only in the full suite (marked here, so the test files stay as they are): the
#: quick tier (-m "not slow") keeps one case of each kind.
_SLOW_CASES = (
    ("test_oracle_match.py::test_rollout_matches_oracle[", ("exact", "legacy-False", "legacy-True-legacy")),
    ("test_grid_search.py::test_stationary_equals_full_on_random_beliefs[", ("-legacy-",)),
)


#: Tests measured at 2 s or more in the quick tier (tests/tier.py writes the list).
with open(os.path.join(os.path.dirname(__file__), "timed_slow.txt")) as _fh:
    _TIMED_SLOW = frozenset(s for s in (x.strip() for x in _fh) if s and not s.startswith("#"))


def pytest_collection_modifyitems(items):
    for item in items:
        if item.nodeid in _TIMED_SLOW or item.nodeid.removeprefix("tests/") in _TIMED_SLOW:
            item.add_marker(pytest.mark.slow)
            continue
        for prefix, parts in _SLOW_CASES:
            if prefix in item.nodeid and any(p in item.nodeid.split("[", 1)[1] for p in parts):
                item.add_marker(pytest.mark.slow)


@pytest.fixture
def rng():
    return np.random.default_rng(20241)


def belief_from(mean0, precision0, alpha0, beta0):
    """A Normal-Gamma belief from its prior parameters (precision0 symmetric positive definite)."""
    import jax.numpy as jnp

    from carx_jax.agent.belief import NormalGamma

    return NormalGamma(mean=mean0, chol=jnp.linalg.cholesky(precision0), alpha=alpha0, beta=beta0)
