"""Same as `mpchgg rollout` (kept for old commands): see `mpchgg rollout --help`."""
import sys

from mpchgg_jax.cli import main

main(["rollout", *sys.argv[1:]])
