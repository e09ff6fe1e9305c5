"""The old name of :mod:`mpchgg_jax.rl.train` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import train as _module

sys.modules[__name__] = _module
