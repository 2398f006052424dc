#!/usr/bin/env bash
# Set up (with test tools) and run the test suite. CI runs exactly this (.ci/run).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
. .venv/bin/activate
. scripts/ros_env.sh
set +e
python -m pytest -q -p no:cacheprovider --durations=25 test/ "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "pytest collected no tests: that is a failure" >&2
  exit 1
fi
exit "$rc"
