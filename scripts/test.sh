#!/usr/bin/env bash
# Set up a virtual environment (./.venv-test) from this checkout and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${HETERO_H_VENV:-.venv-test}
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[dev,peers]"
exec "$VENV/bin/python" -m pytest tests "$@"
