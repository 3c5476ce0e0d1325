#!/usr/bin/env bash
# Install everything the tests need from this repository's files, then lint, type-check and test.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -e ".[test]"
if [ -f deploy/postgres/ensure.sh ]; then bash deploy/postgres/ensure.sh; fi
python3 -m ruff check .
python3 -m mypy
python3 -m pytest -q --durations=15 "$@"
