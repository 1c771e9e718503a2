# Source me (bash): the environment in which this tree's ROS 2 nodes, tests and demo run.
#
#   source scripts/env.sh
#
# - the venv's ROS 2 wheels and this tree's colcon install/ (needle_planner_msgs) on the
#   ament, CMake, library and Python paths;
# - DDS kept on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless the caller set a
#   range; ROS_DOMAIN_ID is left to the caller (tests and the demo keep the caller's, or claim a
#   free one per run when unset, see needle_planner/nodes/dds_isolation.py);
# - numba's on-disk cache inside the tree (.numba_cache/<hash>, ignored by git);
# - `needle-planner` on PATH (install/needle_planner/bin, made by scripts/build.sh).
_np_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
_np_venv="${VENV:-$_np_root/.venv}"
export PATH="$_np_venv/bin:$PATH"
case ":${AMENT_PREFIX_PATH:-}:" in
    *":$_np_venv:"*) ;;
    *) export AMENT_PREFIX_PATH="$_np_venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;;
esac
case ":${CMAKE_PREFIX_PATH:-}:" in
    *":$_np_venv:"*) ;;
    *) export CMAKE_PREFIX_PATH="$_np_venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}" ;;
esac
if [[ -f "$_np_root/install/local_setup.bash" ]]; then
    # colcon's scripts read unset variables; relax `set -u` while they run.
    case $- in *u*) _np_had_u=1; set +u ;; *) _np_had_u=0 ;; esac
    # shellcheck disable=SC1091
    source "$_np_root/install/local_setup.bash"
    [[ $_np_had_u == 1 ]] && set -u
    unset _np_had_u
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# keyed on the core's sources (scripts/numba_cache_dir.sh): numba does not notice edits to
# kernels called across modules; `make setup` compiles the kernels into this directory
if [[ -z "${NUMBA_CACHE_DIR:-}" ]]; then
    NUMBA_CACHE_DIR="$(bash "$_np_root/scripts/numba_cache_dir.sh")"
    export NUMBA_CACHE_DIR
fi
# the command-line tool (only it: the nodes run with `ros2 run needle_planner <node>`)
case ":$PATH:" in
    *":$_np_root/install/needle_planner/bin:"*) ;;
    *) export PATH="$_np_root/install/needle_planner/bin:$PATH" ;;
esac
export PYTHONNOUSERSITE=1
unset _np_root _np_venv
