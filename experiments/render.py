"""Same as `mpchgg render` (kept for old commands): see `mpchgg render --help`."""
import sys

from mpchgg_jax.cli import main

main(["render", *sys.argv[1:]])
