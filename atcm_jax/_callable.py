"""Make a module callable as its main function (``atcm_jax.evaluate(...)``, ``atcm_jax.tune(...)``)."""
import sys


def make_callable(module_name: str, fn_name: str) -> None:
    """Calling module `module_name` calls its attribute `fn_name`."""
    class _CallableModule(type(sys)):
        def __call__(self, *args, **kwargs):
            return getattr(self, fn_name)(*args, **kwargs)

    sys.modules[module_name].__class__ = _CallableModule
