#!/usr/bin/env bash
# Set up a virtual environment (./.venv-test) from this checkout and run the whole test suite
# (tests/ and the notebooks).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${HETERO_H_VENV:-.venv-test}
python3 -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
"$VENV/bin/python" -m pip install -q -e ".[dev,peers]"
# Two workers on this 2-core machine (pytest-xdist; -n auto = one per core), files kept together
# so each worker compiles a file's shared programs once; the notebooks run through nbmake.
exec "$VENV/bin/python" -m pytest tests notebooks --nbmake --nbmake-timeout=600 -n auto --dist loadfile "$@"
