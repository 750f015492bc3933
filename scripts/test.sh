#!/usr/bin/env bash
# `make test`: the unit tests on every core (pytest-xdist), then the real-time tests one at a
# time: hardware-in-the-loop and end-to-end, whose mock sensors, recorders and daemon must keep up
# with their clocks, so nothing else may share the CPU with them. Both phases always run; the exit
# status is the first phase's that failed (pytest's own codes: 5 = no test collected).
# With arguments (make test PYTEST_ARGS=...): one plain pytest run of those.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTEST=(.venv/bin/python -m pytest -q -p no:cacheprovider)
if [ $# -gt 0 ]; then
  exec "${PYTEST[@]}" "$@"
fi
workers=$(nproc 2>/dev/null || echo 1)
[ "$workers" -gt 4 ] && workers=4  # the unit tests' own worker pools and ONNX threads fill the rest
start=$(date +%s)
"${PYTEST[@]}" -n "$workers" tests/unit
unit=$?
"${PYTEST[@]}" -rx tests/hil tests/e2e  # -rx: an accuracy shortfall (XFAIL) prints its figures
realtime=$?
echo "make test: unit tests exit $unit, real-time tests exit $realtime, $(( $(date +%s) - start )) s in all"
[ "$unit" -ne 0 ] && exit "$unit"
exit "$realtime"
