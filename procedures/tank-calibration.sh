#!/usr/bin/env bash
# Tank calibration of the Bubble Box, before a dive.
#
#   procedures/tank-calibration.sh AIR_SESSION WATER_SESSION OUT_DIR [TARGET] [PORT] [WORLD_VIEW [MOUNT]]
#
# AIR_SESSION: each camera in air (housing off) looking at the board, 20-40 views at varied tilt and distance.
# WATER_SESSION: both cameras in their housings in the tank, the board seen by both at once (ChArUco partial
# views are fine). Sessions are capture folders (bubblebox-ctrl capture) or image folders.
# TARGET: board spec (default the 20 x 14 cm ChArUco that fits the corridor). PORT: flat or dome.
# WORLD_VIEW: the frame index in WATER_SESSION of the reference view that sets the world frame (where up is):
# the board hung plumb from its top edge (rows horizontal, checked with a plumb line along one side) at the
# corridor centre, both cameras seeing it (MOUNT plumb, default), or laid face up on a levelled plate (MOUNT
# level). Capture it last. Without it the bundle has no world frame and `reconstruct` needs --up auto.
# HOUSING_ARGS (environment): the nominal housing dimensions in metres for `bubblebox-cal housing`; default for
# a flat port "--distance 0.02 --glass-thickness 0.01" (the Bubble Box port design); a dome needs them, e.g.
# HOUSING_ARGS="--dome-radius 0.05 --glass-thickness 0.008".
# Steps: intrinsics per camera -> housings -> caustic check of each housing -> stereo -> validation -> bundle in
# OUT_DIR/bundle.
# Exits non-zero at the first failing step; the bundle is written only when validation passes.
set -euo pipefail
[ $# -ge 3 ] || { sed -n '2,16p' "$0"; exit 2; }
AIR=$1 WATER=$2 OUT=$3
TARGET=${4:-charuco:10x7:0.020:0.015:DICT_5X5_100}
PORT=${5:-flat}
if [ -z "${HOUSING_ARGS:-}" ]; then
  [ "$PORT" = flat ] || { echo "PORT=$PORT: set HOUSING_ARGS to the dome's dimensions in metres, e.g." \
    'HOUSING_ARGS="--dome-radius 0.05 --glass-thickness 0.008"' >&2; exit 2; }
  HOUSING_ARGS="--distance 0.02 --glass-thickness 0.01"
fi
WORLD=()
[ -n "${6:-}" ] && WORLD=(--world-board "$6" --world-board-mount "${7:-plumb}")
CAL=${BUBBLEBOX_CAL:-bubblebox-cal}
mkdir -p "$OUT"

echo "== 1/5 intrinsics (in air)"
"$CAL" intrinsics "$AIR" --target "$TARGET" --backend opencv --model OPENCV --out "$OUT/intrinsics"
cams=()
for f in "$OUT"/intrinsics/*/*.camera.json; do cams+=("$f"); done
[ ${#cams[@]} -ge 2 ] || { echo "need two calibrated cameras in $OUT/intrinsics" >&2; exit 1; }

echo "== 2/5 housings (one camera at a time, in-air lens held fixed)"
starts=()
for c in "${cams[@]}"; do
  name=$(basename "$c" .camera.json)
  # shellcheck disable=SC2086  # HOUSING_ARGS is a list of options
  # the water detections are shared with the stereo step, in OUT_DIR (never in the session folder)
  "$CAL" housing "$WATER" --target "$TARGET" --intrinsics "$c" --port "$PORT" --camera "$name" $HOUSING_ARGS \
    --detections "$OUT/water-detections.json" --out "$OUT/housing-$name"
  starts+=("$OUT/housing-$name/$name.camera.json")
done

echo "== 3/5 caustic check of the calibrated housings (is a perspective model enough for them? informative)"
for c in "${starts[@]}"; do
  "$CAL" caustic-check "$c" --range 0.10:0.31 --plot "$OUT/caustic-$(basename "$c" .camera.json).png" || true
done

echo "== 4/5 stereo (rig_from_camera, housings refined jointly)"
"$CAL" stereo "$WATER" --target "$TARGET" --cameras "$(IFS=,; echo "${starts[*]}")" --refine-housings \
  ${WORLD[@]+"${WORLD[@]}"} --detections "$OUT/water-detections.json" --out "$OUT/stereo"
[ ${#WORLD[@]} -gt 0 ] || echo "note: no WORLD_VIEW given: the bundle will have no world frame (reconstruct --up auto)"

echo "== 5/5 bundle + validation (k-fold cross-validation included)"
"$CAL" bundle import $(for c in "$OUT"/stereo/cam*.camera.json; do printf -- '--camera %s ' "$c"; done) \
  --rig "$OUT/stereo/result.json" --out "$OUT/bundle"
"$CAL" validate "$OUT/bundle" --session "$WATER" --target "$TARGET" --detections "$OUT/water-detections.json" --kfold 4
echo "tank calibration PASSED: $OUT/bundle (deploy with procedures/deploy.sh)"
