#!/usr/bin/env bash
# Set up a virtual environment (./.venv-demo) from this checkout and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${HETERO_H_VENV:-.venv-demo}
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e .
exec "$VENV/bin/hetero-h" reproduce --quick "$@"
