#!/usr/bin/env bash
# Build the ROS 2 packages of this tree (msg_defs/ = needle_planner_msgs, . = needle_planner)
# with colcon into build/ install/ log/, against the ROS 2 wheels installed in .venv.
#
# Usage: scripts/build.sh [extra colcon build arguments]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${VENV:-$ROOT/.venv}"
cd "$ROOT"
export PATH="$VENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
export PYTHONNOUSERSITE=1
"$VENV/bin/colcon" --log-base log build \
    --paths msg_defs . \
    --build-base build --install-base install \
    --symlink-install \
    --event-handlers console_cohesion- console_direct- status- summary+ \
    --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF \
    "$@"
# `needle-planner` on PATH after `source scripts/env.sh` (which adds install/needle_planner/bin),
# without the nodes' executables (`ros2 run` finds those in lib/needle_planner).
mkdir -p install/needle_planner/bin
ln -sfn ../lib/needle_planner/needle-planner install/needle_planner/bin/needle-planner
