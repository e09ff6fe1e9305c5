"""The old name of :mod:`mpchgg_jax.rl.rollout` (an alias: the same module)."""
import sys

from mpchgg_jax.rl import rollout as _module

sys.modules[__name__] = _module
