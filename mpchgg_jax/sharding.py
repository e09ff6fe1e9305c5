"""The old name of :mod:`mpchgg_jax.runtime.sharding` (an alias: the same module)."""
import sys

from mpchgg_jax.runtime import sharding as _module

sys.modules[__name__] = _module
