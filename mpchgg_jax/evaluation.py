"""The old name of :mod:`mpchgg_jax.eval.scoring` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import scoring as _module

sys.modules[__name__] = _module
