import jax
import numpy as np
import pytest

import jaxhydro as jh

assert jax.config.jax_enable_x64, "jaxhydro must enable float64 on import"


@pytest.fixture(scope="session")
def plant0():
    return jh.default_plant(payload=0.0)


@pytest.fixture(scope="session")
def plant10():
    return jh.default_plant(payload=10.0)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
