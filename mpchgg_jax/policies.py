"""The old name of :mod:`mpchgg_jax.eval.policies` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import policies as _module

sys.modules[__name__] = _module
