"""The old name of :mod:`mpchgg_jax.runtime.distributed` (an alias: the same module)."""
import sys

from mpchgg_jax.runtime import distributed as _module

sys.modules[__name__] = _module
