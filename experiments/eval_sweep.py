"""Same as `mpchgg eval-sweep` (kept for old commands): see `mpchgg eval-sweep --help`."""
import sys

from mpchgg_jax.cli import main

main(["eval-sweep", *sys.argv[1:]])
