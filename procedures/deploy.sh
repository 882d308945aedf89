#!/usr/bin/env bash
# Deploy a validated bundle to the box's computer and show what is active there.
#
#   procedures/deploy.sh BUNDLE user@box:/opt/bubblebox/calibration     (or a mounted /path)
#   procedures/deploy.sh --rollback user@box:/opt/bubblebox/calibration
#
# Over OpenSSH with the user's own host-key checking; the switch on the box is atomic and the last bundles are
# kept for rollback. FAIL and unvalidated bundles are refused; WARN needs --force, and the first deploy to a new
# box needs --init (pass them after the target).
set -euo pipefail
CAL=${BUBBLEBOX_CAL:-bubblebox-cal}
if [ "${1:-}" = "--rollback" ]; then
  [ $# -eq 2 ] || { sed -n '2,9p' "$0"; exit 2; }
  "$CAL" deploy --rollback --to "$2"
  "$CAL" deployed --on "$2"
  exit 0
fi
[ $# -ge 2 ] || { sed -n '2,9p' "$0"; exit 2; }
"$CAL" deploy "$1" --to "$2" "${@:3}"
"$CAL" deployed --on "$2"
