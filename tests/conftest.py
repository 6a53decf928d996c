"""Shared test configuration: markers, the float64 fixture, GPU skipping, compiled programs released per module, reach demonstrations."""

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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module. Every CPU executable keeps a few
    memory mappings (about six), and the whole suite compiles enough programs to pass the
    kernel's limit on mappings per process (vm.max_map_count, 65530 by default), where the
    next compilation crashes; programs a later module needs are compiled again."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    """A folder holding reach.npz: 4 expert demonstrations of the reach scene, goal moved in each."""
    from envs import data

    d = tmp_path_factory.mktemp("demos")
    demos, _ = data.generate("reach", 4, batch=4, goal_change_prob=1.0)
    data.save(d / "reach.npz", demos)
    return d
