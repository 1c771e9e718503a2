#!/usr/bin/env bash
# `make test`'s pytest runs (inside scripts/env.sh): every test but the node tests in
# PYTEST_WORKERS processes (pytest-xdist, default 2; 0 runs them in this process), each test
# file in one worker so its module fixtures are built once; then the node tests (test/ros) in
# one process, as before: they start ROS node processes and time their answers, so they do
# not share the machine with other tests. Arguments go to both runs (e.g. -x, -k NAME).
# Exit status: the first failing run's; "no test selected" (5) in one run only is not a
# failure (a -k that picks tests of one part).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
workers="${PYTEST_WORKERS:-2}"
python -m pytest test/ --ignore=test/ros -n "$workers" --dist loadfile "$@"
core=$?
python -m pytest test/ros "$@"
ros=$?
if [[ $core -eq 5 && $ros -eq 5 ]]; then exit 5; fi
for rc in "$core" "$ros"; do
  if [[ $rc -ne 0 && $rc -ne 5 ]]; then exit "$rc"; fi
done
exit 0
