"""Same as `mpchgg report` (kept for old commands): see `mpchgg report --help`."""
import sys

from mpchgg_jax.cli import main

main(["report", *sys.argv[1:]])
