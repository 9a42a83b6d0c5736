#!/usr/bin/env bash
# Issue 41's check that LeRobot itself loads what `llarva demos --format lerobot` writes: a venv
# with LeRobot (0.4.4 by default, the newest for Python 3.11), then for keyframe and joint
# velocity control the same demos written in both formats, and scripts/lerobot_load.py comparing
# every frame LeRobot loads with the episodes. Needs PyPI (LeRobot pulls torch: a few GB); CI
# does not run it.
#
#   scripts/lerobot_check.sh                       # builds the binary, makes the venv
#   LLARVA=target/release/llarva VENV=/tmp/lr scripts/lerobot_check.sh
#
# Environment: LEROBOT (the pip requirement, lerobot==0.4.4), VENV (target/lerobot-venv), WORK
# (target/lerobot-check), LLARVA (built when unset), EPISODES (3 per task).
set -euo pipefail
cd "$(dirname "$0")/.."
LEROBOT=${LEROBOT:-lerobot==0.4.4}
VENV=${VENV:-target/lerobot-venv}
WORK=${WORK:-target/lerobot-check}
EPISODES=${EPISODES:-3}
if [ -z "${LLARVA:-}" ]; then
  cargo build --release -p llarva-cli
  LLARVA=target/release/llarva
fi
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "$LEROBOT"
fi
rm -rf "$WORK"
mkdir -p "$WORK"
check() { # control tasks
  local name=${1// /_}
  for format in llava lerobot; do
    "$LLARVA" demos --task "$2" --control "$1" --episodes "$EPISODES" --image-size 128 \
      --format "$format" --out "$WORK/$name-$format"
  done
  HF_HUB_OFFLINE=1 "$VENV/bin/python" scripts/lerobot_load.py "$WORK/$name-lerobot" "$WORK/$name-llava" "$2"
}
check keyframe reach_target,pick_and_lift,open_drawer
check "joint velocity" reach_target,push_buttons
