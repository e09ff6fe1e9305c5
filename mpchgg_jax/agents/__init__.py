"""The old name of :mod:`mpchgg_jax.rl` (an alias: the same package and modules)."""
import sys

import mpchgg_jax.rl as _package
import mpchgg_jax.rl.ddpg
import mpchgg_jax.rl.her
import mpchgg_jax.rl.networks
import mpchgg_jax.rl.normaliser  # noqa: F401  (registered below)

sys.modules[__name__] = _package
sys.modules[__name__ + '.ddpg'] = sys.modules['mpchgg_jax.rl.ddpg']
sys.modules[__name__ + '.her'] = sys.modules['mpchgg_jax.rl.her']
sys.modules[__name__ + '.networks'] = sys.modules['mpchgg_jax.rl.networks']
sys.modules[__name__ + '.normaliser'] = sys.modules['mpchgg_jax.rl.normaliser']
