#!/usr/bin/env bash
# Field health check on deck, between dives: is the deployed calibration still right?
#
#   procedures/field-health-check.sh BUNDLE SESSION [TARGET]      board session
#   procedures/field-health-check.sh BUNDLE SESSION bubbles       bubble footage (no board needed)
#
# Board: SESSION is a short capture (10-20 synchronized frames) of the board held in the corridor, both cameras;
# BUNDLE is re-checked against it (reprojection, epipolar consistency, metric scale, coverage), not changed.
# Bubbles: SESSION is ordinary bubble footage (at least 100 bubble observations seen by both cameras, e.g. 40
# frames of 15 bubbles); `bubblebox-cal health` checks the matched bubble centres through the refractive model
# (epipolar distance in px and mm), the matched fraction, the bubbles' rise direction against the bundle's
# vertical and the physical plausibility of rise speeds and sizes (docs/reconstruction.md, "Field health check").
# Exit 0 PASS, 1 WARN/FAIL (recalibrate before the next dive), 2 bad input.
set -euo pipefail
[ $# -ge 2 ] || { sed -n '2,14p' "$0"; exit 2; }
CAL=${BUBBLEBOX_CAL:-bubblebox-cal}
if [ "${3:-}" = bubbles ]; then
  exec "$CAL" health "$1" "$2"
fi
TARGET=${3:-charuco:10x7:0.020:0.015:DICT_5X5_100}
"$CAL" validate "$1" --session "$2" --target "$TARGET" --no-write
