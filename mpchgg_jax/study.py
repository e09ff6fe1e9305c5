"""The old name of :mod:`mpchgg_jax.eval.study` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import study as _module

sys.modules[__name__] = _module
