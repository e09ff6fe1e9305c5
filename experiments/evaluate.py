"""Same as `mpchgg evaluate` (kept for old commands): see `mpchgg evaluate --help`."""
import sys

from mpchgg_jax.cli import main

main(["evaluate", *sys.argv[1:]])
