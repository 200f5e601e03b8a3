"""Suite-wide fixtures and settings."""
import gc
import os

# The suite is compile-bound (small rollouts, many shapes): LLVM's optimisation of the CPU
# code costs more than it saves. Set ATCM_TEST_XLA_OPT=1 to test the optimised code instead.
# (Read when the backend starts, so this must run before any test touches a device.)
FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
if os.environ.get("ATCM_TEST_XLA_OPT", "0") in ("", "0"):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {FAST_COMPILE}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _fresh_compiler_state():
    """Each test module starts without the executables of the modules before it: late in a
    full run the held programs (fine-map rollouts among them) made XLA abort while
    compiling or caching a new one. The persistent cache keeps recompiles cheap."""
    jax.clear_caches()
    gc.collect()
    yield
