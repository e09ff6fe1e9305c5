"""The old name of :mod:`mpchgg_jax.rl.runs` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import runs as _module

sys.modules[__name__] = _module
