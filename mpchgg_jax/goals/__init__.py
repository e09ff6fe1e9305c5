"""The old name of :mod:`mpchgg_jax.hgg` (an alias: the same package and modules)."""
import sys

import mpchgg_jax.hgg as _package
import mpchgg_jax.hgg.hook
import mpchgg_jax.hgg.matching
import mpchgg_jax.hgg.pool
import mpchgg_jax.hgg.selection  # noqa: F401  (registered below)

sys.modules[__name__] = _package
sys.modules[__name__ + '.hgg'] = sys.modules['mpchgg_jax.hgg.selection']
sys.modules[__name__ + '.hook'] = sys.modules['mpchgg_jax.hgg.hook']
sys.modules[__name__ + '.matching'] = sys.modules['mpchgg_jax.hgg.matching']
sys.modules[__name__ + '.pool'] = sys.modules['mpchgg_jax.hgg.pool']
