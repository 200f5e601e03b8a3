"""Suite-wide fixtures."""
import gc

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _fresh_compiler_state():
    """Each test module starts without the executables of the modules before it: late in a
    full run the held programs (fine-map rollouts among them) made XLA abort while
    compiling or caching a new one. The persistent cache keeps recompiles cheap."""
    jax.clear_caches()
    gc.collect()
    yield
