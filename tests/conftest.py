import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

DTYPES = [np.float32, np.float64]


@pytest.fixture(params=DTYPES, ids=["f32", "f64"])
def dtype(request):
    return request.param
