"""The old name of :mod:`mpchgg_jax.eval.protocol` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import protocol as _module

sys.modules[__name__] = _module
