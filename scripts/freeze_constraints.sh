#!/usr/bin/env bash
# Rewrite constraints.txt from what is installed in .venv (after changing requirements/*.txt and
# installing them). Distributions that a ROS wheel installs under its ROS package name
# (e.g. "rclpy" inside the wheel "ros-rclpy") are dropped: they are not on PyPI by that name.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$ROOT/.venv/bin/pip" freeze --all | "$ROOT/.venv/bin/python" -c '
import re, sys
norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
pins = dict((norm(n), v) for n, _, v in (ln.strip().partition("==") for ln in sys.stdin) if v)
print("# Pinned versions of every Python distribution installed into .venv by `make setup`")
print("# (core, ROS 2 wheels from PyPI, colcon, test tools). Regenerate with")
print("# scripts/freeze_constraints.sh after changing requirements/*.txt, and commit both.")
for name in sorted(pins):
    if not name.startswith("ros-") and "ros-" + name in pins:
        continue
    print(f"{name}=={pins[name]}")
' > "$ROOT/constraints.txt.new"
mv "$ROOT/constraints.txt.new" "$ROOT/constraints.txt"
