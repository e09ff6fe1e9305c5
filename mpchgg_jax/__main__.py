"""``python -m mpchgg_jax <command> ...``: the ``mpchgg`` console command."""
from mpchgg_jax.cli import main

main()
