#!/usr/bin/env bash
# The main job on the bundled data: the live reward node, fed a bundled rollout bag over DDS
# (loopback) against a bundled demo, printing each reward and the episode return.
#   bash scripts/live_demo.sh [TASK] [ROLLOUT]     (default drawer-open-v3 rollout_000)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
. scripts/ros_env.sh
# The node pairs depth with colour here (the demo knows its objects): Fast DDS's default shared-memory segment
# holds only a few RGB-D frames, and best-effort frames that do not fit are lost (docs/performance.md).
export FASTRTPS_DEFAULT_PROFILES_FILE=${FASTRTPS_DEFAULT_PROFILES_FILE:-$PWD/config/fastdds_large_data.xml}
python scripts/live_demo.py "${1:-drawer-open-v3}" "${2:-rollout_000}"
