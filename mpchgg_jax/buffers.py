"""The old name of :mod:`mpchgg_jax.rl.replay` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import replay as _module

sys.modules[__name__] = _module
