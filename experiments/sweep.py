"""Same as `mpchgg sweep` (kept for old commands): see `mpchgg sweep --help`."""
import sys

from mpchgg_jax.cli import main

main(["sweep", *sys.argv[1:]])
