"""Shared test configuration: markers, the float64 fixture, GPU skipping."""

from __future__ import annotations

import jax
import pytest


def _has_gpu() -> bool:
    try:
        return any(d.platform == "gpu" for d in jax.devices())
    except RuntimeError:
        return False


def pytest_collection_modifyitems(config, items):
    if _has_gpu():
        return
    skip_gpu = pytest.mark.skip(reason="needs a GPU; JAX sees only " + jax.default_backend())
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip_gpu)


@pytest.fixture
def x64():
    """Run the test with jax_enable_x64 on; the previous value is restored afterwards."""
    from tests.helpers import enable_x64

    with enable_x64():
        yield
