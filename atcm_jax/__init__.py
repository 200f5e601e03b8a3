"""atcm-jax: a JAX-vectorized batch simulator of the ATCM obstacle-avoidance system."""
from .params import Params
from .world import World
from .scan import Scan, scan, scan_batch
from .geometry import beam_angles, beam_to_world, world_to_cell

__version__ = "0.1.0"
__all__ = ["Params", "World", "Scan", "scan", "scan_batch", "beam_angles", "beam_to_world",
           "world_to_cell", "__version__"]


def __getattr__(name):
    # ``atcm_jax.tune(...)`` (the module is callable) without importing it with the package
    if name == "tune":
        import importlib
        return importlib.import_module(".tune", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
