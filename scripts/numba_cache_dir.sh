#!/usr/bin/env bash
# Print numba's on-disk cache directory of this tree: .numba_cache/<hash of the core's sources>.
# numba checks only a cached function's own file, not the kernels it calls from other modules,
# so the directory is keyed on every core source: an edit anywhere starts a fresh cache. The
# Makefile and scripts/env.sh both take the directory from here (one rule).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
hash="$(cd "$ROOT" && find needle_planner/core -name '*.py' -print0 | LC_ALL=C sort -z \
    | xargs -0 cat | sha256sum | cut -c1-12)"
echo "$ROOT/.numba_cache/$hash"
