"""The old name of :mod:`mpchgg_jax.eval.plotting` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import plotting as _module

sys.modules[__name__] = _module
