"""The old name of :mod:`mpchgg_jax.rl.config` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import config as _module

sys.modules[__name__] = _module
