"""The old name of :mod:`mpchgg_jax.rl.checkpoint` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import checkpoint as _module

sys.modules[__name__] = _module
