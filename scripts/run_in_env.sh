#!/usr/bin/env bash
# Run a command in the environment of scripts/env.sh, e.g.
#   scripts/run_in_env.sh python -m pytest test/ros -q
set -euo pipefail
# shellcheck disable=SC1091
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
exec "$@"
