"""The old name of :mod:`mpchgg_jax.eval.render` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import render as _module

sys.modules[__name__] = _module
