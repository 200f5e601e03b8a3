"""atcm-jax: a JAX-vectorized batch simulator of the ATCM obstacle-avoidance system."""
from .params import Params
from .world import World
from .scan import Scan, scan, scan_batch
from .geometry import beam_angles, beam_to_world, world_to_cell
from .step import rollout, rollout_batch

__version__ = "0.1.0"
__all__ = ["Params", "World", "Scan", "scan", "scan_batch", "beam_angles", "beam_to_world",
           "world_to_cell", "rollout", "rollout_batch", "__version__"]


def __getattr__(name):
    # ``atcm_jax.tune(...)`` and ``atcm_jax.evaluate(...)`` (the modules are callable) without
    # importing them with the package
    if name in ("tune", "evaluate"):
        import importlib
        return importlib.import_module("." + name, __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
