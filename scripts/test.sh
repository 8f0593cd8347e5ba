#!/usr/bin/env bash
# The whole suite: lint, then pytest with the localhost-only DDS settings. Non-zero on any failure.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=ros_env.sh
source scripts/ros_env.sh
.venv/bin/ruff check .
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "error: pytest collected no tests" >&2
    exit 1
fi
exit "$rc"
