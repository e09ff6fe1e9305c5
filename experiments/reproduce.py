"""Same as `mpchgg reproduce` (kept for old commands): see `mpchgg reproduce --help`."""
import sys

from mpchgg_jax.cli import main

main(["reproduce", *sys.argv[1:]])
