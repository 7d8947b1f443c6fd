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
# so each worker compiles a file's shared programs once, longest files first (tests/conftest.py:
# pytest_collection_modifyitems; xdist's own reordering off); the notebooks run through nbmake.
# A guard (README, "CI"): a test still running after HETERO_H_TEST_TIMEOUT seconds has its
# tracebacks dumped and its worker ended (tests/conftest.py: faulthandler's watchdog, which also
# ends a hang that holds the GIL), which then counts as a crash; tests that crashed a worker are
# rerun once, serially, and only when nothing else failed: an assertion that fails is never
# retried.
FAILED=$(mktemp)
trap 'rm -f "$FAILED"' EXIT
export HETERO_H_TEST_TIMEOUT=${HETERO_H_TEST_TIMEOUT:-1200}
rc=0
HETERO_H_FAILED=$FAILED "$VENV/bin/python" -m pytest tests notebooks --nbmake --nbmake-timeout=600 \
  -n auto --dist loadfile --no-loadscope-reorder "$@" || rc=$?
if [ "$rc" -eq 1 ] && [ -s "$FAILED" ] && ! grep -q '^fail ' "$FAILED"; then
  mapfile -t CRASHED < <(sed -n 's/^crash //p' "$FAILED" | sort -u)
  echo "== ${#CRASHED[@]} test(s) crashed a worker (native crash or hang); rerunning them once, serially:"
  printf '   %s\n' "${CRASHED[@]}"
  rc=0
  "$VENV/bin/python" -m pytest --nbmake --nbmake-timeout=600 "$@" "${CRASHED[@]}" || rc=$?
fi
exit "$rc"
