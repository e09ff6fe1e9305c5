"""The old name of :mod:`mpchgg_jax.eval.report` (an alias: the same module)."""
import sys

from mpchgg_jax.eval import report as _module

sys.modules[__name__] = _module
