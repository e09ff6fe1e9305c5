"""The old name of :mod:`mpchgg_jax.runtime.compile_cache` (an alias: the same module)."""
import sys

from mpchgg_jax.runtime import compile_cache as _module

sys.modules[__name__] = _module
