"""Same as `mpchgg train` (kept for old commands): see `mpchgg train --help`."""
import sys

from mpchgg_jax.cli import main

main(["train", *sys.argv[1:]])
