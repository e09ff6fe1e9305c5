#!/usr/bin/env bash
# Re-resolve the CPU install's exact versions from pyproject's ranges into constraints-cpu.txt:
# a fresh virtual environment, the newest versions the ranges allow, then a freeze.
#   bash tools/refresh-constraints.sh
# After a refresh, run the whole suite on the new set (`bash .ci/run`) before committing it.
set -euo pipefail
cd "$(dirname "$0")/.."
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --upgrade pip
"$tmp/venv/bin/python" -m pip install -q ".[dev]"
{
  echo "# Exact versions of the CPU install (pip install -c constraints-cpu.txt ...), resolved by"
  echo "# tools/refresh-constraints.sh on $(date -u +%F) with $("$tmp/venv/bin/python" --version)."
  "$tmp/venv/bin/python" -m pip freeze --exclude-editable --exclude mpchgg_jax --exclude pip
} > constraints-cpu.txt
echo "wrote constraints-cpu.txt ($(grep -vc '^#' constraints-cpu.txt) packages)"
