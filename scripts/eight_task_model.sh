#!/usr/bin/env bash
# The eight-task LLARVA keyframe model from scratch (issue 39): llarva-tiny's decoder over the
# convolutional tower (`--config llarva-tiny-conv`), from the RGB frame and the instruction
# alone, trained on the scripted expert's keyframe demos of all eight tasks in two parts of
# step 1, as s8 was (docs/training.md, "s8: eight tasks from scratch"; s8 is the
# models/llarva-kf8 of commit 391e5df; the folder now holds a10d, s8 trained on as
# docs/training.md's "a10" section says, with the commands given there).
#
#   scripts/eight_task_model.sh                   # the recipe of s8
#   INIT=models/llarva-kf8 STEPS=1500 scripts/eight_task_model.sh   # continue from it instead
#   SCALE=smoke scripts/eight_task_model.sh       # the same pipeline at toy size, in minutes
#
# Environment: SCALE (full | smoke), WORK (target/eight-task-model), LLARVA (the binary; built
# when unset), EPISODES (clean demos per task; 800), REACH_MORE (more reach_target demos, which
# have one keyframe each; 4 000), NOISY (noisy demos per task; 250), GROUND_STEPS (steps of 32
# of the grounding part; 600), STEPS (steps of the mixed part; 1 500; s8 is its checkpoint at
# 1 250), INIT (a model folder to continue from: the grounding part is skipped
# and the mixed part starts from it). Each stage is skipped when its output exists. Needs
# python3 (the balance file and the fed-value weight).
set -euo pipefail
cd "$(dirname "$0")/.."

SCALE=${SCALE:-full}
WORK=${WORK:-target/eight-task-model}
case "$SCALE" in
  full) EPISODES=${EPISODES:-800}; REACH_MORE=${REACH_MORE:-4000}; NOISY=${NOISY:-250}
    GROUND_STEPS=${GROUND_STEPS:-600}; STEPS=${STEPS:-1500}; BATCH=32; EVAL="--episodes 25 --seeds 5" ;;
  smoke) EPISODES=3; REACH_MORE=3; NOISY=2; GROUND_STEPS=${GROUND_STEPS:-3}; STEPS=${STEPS:-3}
    BATCH=4; EVAL="--episodes 1 --seeds 1" ;;
  *) echo "SCALE must be full or smoke" >&2; exit 2 ;;
esac
if [ -z "${LLARVA:-}" ]; then
  cargo build --release -p llarva-cli
  LLARVA=target/release/llarva
fi
mkdir -p "$WORK"
ALL=reach_target,pick_and_lift,push_buttons,slide_block,stack_blocks,destack,open_drawer,put_in_drawer

# Training scenes from seed 400 000 (clean), 500 000 (more reach_target), 600 000 (noisy: the
# expert executed with noise, recorded clean, DART); the evaluation starts at 1 000 000.
[ -f "$WORK/clean/grounding.json" ] ||
  "$LLARVA" demos --task "$ALL" --control keyframe --episodes "$EPISODES" --seed 400000 --out "$WORK/clean"
[ -f "$WORK/reach/grounding.json" ] ||
  "$LLARVA" demos --task reach_target --control keyframe --episodes "$REACH_MORE" --seed 500000 --out "$WORK/reach"
[ -f "$WORK/noisy/grounding.json" ] ||
  "$LLARVA" demos --task "$ALL" --control keyframe --episodes "$NOISY" --seed 600000 --noise 0.5 --out "$WORK/noisy"
# A second copy of the clean records of the five tasks with fewest, so the tasks' shares are
# less unequal (their images are named relative to the folder, so the copy lives there).
[ -f "$WORK/clean/balance.json" ] ||
  python3 - "$WORK/clean" <<'PY'
import json, sys
keep = {"pick_and_lift", "push_buttons", "slide_block", "destack", "open_drawer"}
records = json.load(open(f"{sys.argv[1]}/annotations.json"))
json.dump([r for r in records if r["id"].rsplit("_", 2)[0] in keep], open(f"{sys.argv[1]}/balance.json", "w"))
PY
DATA=("$WORK/clean/annotations.json" "$WORK/noisy/annotations.json" "$WORK/reach/annotations.json")
GROUND=("$WORK/clean/grounding.json" "$WORK/reach/grounding.json")

# Step 1, part 1: mostly grounding questions ("where is the olive block?"), where the decoder
# learns to point at the named object; the statistics of every task's actions are set here.
if [ -z "${INIT:-}" ]; then
  [ -f "$WORK/grounded/model.safetensors" ] ||
    "$LLARVA" pretrain --config llarva-tiny-conv --data "${DATA[@]}" --grounding "${GROUND[@]}" \
      --grounding-share 0.95 --batch-size "$BATCH" --max-steps "$GROUND_STEPS" --lr 3e-4 --warmup 20 \
      --checkpoint-every 150 --no-augment --resume --out "$WORK/grounded"
  # The fed-value loss (weight 30): the image token each keyframe action is fed, and the token
  # of every object of every grounding frame, must say its 3-D position.
  if [ ! -f "$WORK/grounded_fed/config.json" ]; then
    rm -rf "$WORK/grounded_fed.tmp" && cp -r "$WORK/grounded" "$WORK/grounded_fed.tmp"
    rm -rf "$WORK/grounded_fed.tmp/checkpoints"
    python3 -c 'import json, sys; p = sys.argv[1]; c = json.load(open(p)); c["fed_value_weight"] = 30.0; json.dump(c, open(p, "w"), indent=2)' \
      "$WORK/grounded_fed.tmp/config.json"
    mv "$WORK/grounded_fed.tmp" "$WORK/grounded_fed"
  fi
  INIT="$WORK/grounded_fed"
fi
# Part 2: every task's keyframe records (70 %) and the grounding questions (30 %), without the
# gradient clip.
[ -f "$WORK/model/model.safetensors" ] ||
  "$LLARVA" pretrain --init "$INIT" --data "${DATA[@]}" "$WORK/clean/balance.json" \
    --grounding "${GROUND[@]}" --grounding-share 0.3 --max-grad-norm 0 --batch-size "$BATCH" \
    --max-steps "$STEPS" --lr 3e-4 --warmup 30 --checkpoint-every 250 --no-augment --resume \
    --out "$WORK/model"

# The simulator's score on the evaluation scenes, and the keyframe error.
# shellcheck disable=SC2086
"$LLARVA" eval --sim --model "$WORK/model" --adapter none --task all $EVAL --jobs 2 \
  --json "$WORK/eval.json"
"$LLARVA" eval --sim --probe --control keyframe --model "$WORK/model" --adapter none --task all \
  ${EVAL%--seeds*} --jobs 2 --json "$WORK/probe.json"
