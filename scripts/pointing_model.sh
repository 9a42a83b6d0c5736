#!/usr/bin/env bash
# The LLaVA-style keyframe model that points (issue 39): llarva-tiny's decoder over the
# convolutional tower (`--config llarva-tiny-conv`), pre-trained on reach_target's keyframe
# demos and grounding questions about every sphere of their frames, from the RGB frame and the
# instruction alone. The pointing head writes the trace's points; the keyframe's x and y are
# where the ray through its point meets the height the decoder writes. Then the binding check
# (grounding questions on held-out scenes) and the simulator's score.
#
# The models measured in docs/training.md (p6, then p12) reached their weights by a longer path,
# as the design changed under them: this script's grounding part with the earlier preset, then
# 500 steps of the mixed part on 1 500 scenes, its number rows set to the parabola, 500 more,
# 1 500 steps on all 6 000, then 250 and 600 steps with the noisy demos too (p6); then 600 steps
# with the fed-value loss at weight 10, 800 at 30, 600 with the dense height targets and 600 more
# without the gradient clip (p12), 600 more (p13), and a DAgger round of 400 (p16). This script
# runs the settled recipe in one go; it has run at smoke scale.
#
#   scripts/pointing_model.sh               # the full recipe (about 3 hours on 2 cores)
#   SCALE=smoke scripts/pointing_model.sh   # the same pipeline at toy size, in minutes
#
# Environment: SCALE (full | smoke), WORK (target/pointing-model), LLARVA (the binary; built
# when unset), GROUND_STEPS (steps of 32 of the grounding part; 1 000 in full), STEPS (steps of
# the mixed part; 2 500), NOISY_STEPS (steps of the part with the noisy demos; 850), DENSE_STEPS
# (steps of the last part, with the fed-value loss and the dense height targets; 1 200), SHARE
# (the mixed parts' share of grounding steps; 0.2), DAGGER_ROUNDS (rounds of the model playing
# 3 000 training scenes and training on the expert's keyframes after its misses; 1, as p16 of
# docs/training.md, whose second round did not gain), DAGGER_STEPS (steps of each round; 400).
# Each stage is skipped when its output exists; training resumes from its checkpoint. Needs
# python3 (to set the fed-value weight and to keep the records after a miss).
set -euo pipefail
cd "$(dirname "$0")/.."

SCALE=${SCALE:-full}
WORK=${WORK:-target/pointing-model}
SHARE=${SHARE:-0.2}
case "$SCALE" in
  full) EPISODES=1500; MORE=4500; NOISY=3000; HELD_OUT=200; GROUND_STEPS=${GROUND_STEPS:-1000}
    STEPS=${STEPS:-2500}; NOISY_STEPS=${NOISY_STEPS:-850}; DENSE_STEPS=${DENSE_STEPS:-1200}; BATCH=32; EVAL="--episodes 25 --seeds 5"
    DAGGER_EPISODES=3000; DAGGER_ROUNDS=${DAGGER_ROUNDS:-1}; DAGGER_STEPS=${DAGGER_STEPS:-400} ;;
  smoke) EPISODES=12; MORE=12; NOISY=4; HELD_OUT=4; GROUND_STEPS=${GROUND_STEPS:-4}; STEPS=${STEPS:-4}
    NOISY_STEPS=${NOISY_STEPS:-4}; DENSE_STEPS=${DENSE_STEPS:-4}; BATCH=4; EVAL="--episodes 2 --seeds 1"
    DAGGER_EPISODES=4; DAGGER_ROUNDS=${DAGGER_ROUNDS:-1}; DAGGER_STEPS=${DAGGER_STEPS:-4} ;;
  *) echo "SCALE must be full or smoke" >&2; exit 2 ;;
esac
if [ -z "${LLARVA:-}" ]; then
  cargo build --release -p llarva-cli
  LLARVA=target/release/llarva
fi
mkdir -p "$WORK"

# Training scenes from seed 400 000; held-out scenes from 2 000 000 (the evaluation's start at
# 1 000 000).
[ -f "$WORK/reach_train/grounding.json" ] ||
  "$LLARVA" demos --task reach_target --control keyframe --episodes "$EPISODES" --seed 400000 \
    --out "$WORK/reach_train"
[ -f "$WORK/reach_more/grounding.json" ] ||
  "$LLARVA" demos --task reach_target --control keyframe --episodes "$MORE" --seed 500000 \
    --out "$WORK/reach_more"
# The expert executed with noise (DART): records of getting back on track, as a policy must
# after a keyframe that lands short.
[ -f "$WORK/reach_noisy/grounding.json" ] ||
  "$LLARVA" demos --task reach_target --control keyframe --episodes "$NOISY" --seed 600000 \
    --noise 0.5 --out "$WORK/reach_noisy"
[ -f "$WORK/reach_heldout/grounding.json" ] ||
  "$LLARVA" demos --task reach_target --control keyframe --episodes "$HELD_OUT" --seed 2000000 \
    --out "$WORK/reach_heldout"

# Step 1 in three parts, every weight training, no augmentation. First mostly grounding
# questions, where the decoder learns to point at the named sphere (with the mix from the
# start it stays at pointing at any sphere: docs/training.md); then, from that model, the
# keyframe records of all 6 000 training scenes (80 %) and the questions (20 %); then the same
# with the noisy demos' records too, at a lower learning rate.
[ -f "$WORK/grounded/model.safetensors" ] ||
  "$LLARVA" pretrain --config llarva-tiny-conv --data "$WORK/reach_train/annotations.json" \
    --grounding "$WORK/reach_train/grounding.json" --grounding-share 0.95 \
    --batch-size "$BATCH" --max-steps "$GROUND_STEPS" --warmup 20 --checkpoint-every 125 \
    --no-augment --resume --out "$WORK/grounded"
[ -f "$WORK/mixed/model.safetensors" ] ||
  "$LLARVA" pretrain --init "$WORK/grounded" \
    --data "$WORK/reach_train/annotations.json" "$WORK/reach_more/annotations.json" \
    --grounding "$WORK/reach_train/grounding.json" "$WORK/reach_more/grounding.json" \
    --grounding-share "$SHARE" \
    --batch-size "$BATCH" --max-steps "$STEPS" --lr 3e-4 --warmup 20 --checkpoint-every 250 \
    --no-augment --resume --out "$WORK/mixed"
[ -f "$WORK/noisy/model.safetensors" ] ||
  "$LLARVA" pretrain --init "$WORK/mixed" \
    --data "$WORK/reach_train/annotations.json" "$WORK/reach_more/annotations.json" \
    "$WORK/reach_noisy/annotations.json" \
    --grounding "$WORK/reach_train/grounding.json" "$WORK/reach_more/grounding.json" \
    --grounding-share "$SHARE" \
    --batch-size "$BATCH" --max-steps "$NOISY_STEPS" --lr 2e-4 --warmup 20 --checkpoint-every 100 \
    --no-augment --resume --out "$WORK/noisy"
# Then the fed-value loss (weight 30): the image token each keyframe action is fed, and the
# token of every sphere of every grounding frame, must say its 3-D position. Without the
# gradient clip, so that the keyframe steps' large gradients do not shrink the decoder's updates
# (docs/training.md, "Dense height targets for every object").
if [ ! -f "$WORK/noisy_fed/config.json" ]; then
  rm -rf "$WORK/noisy_fed.tmp" && cp -r "$WORK/noisy" "$WORK/noisy_fed.tmp"
  rm -rf "$WORK/noisy_fed.tmp/checkpoints"
  python3 -c 'import json, sys; p = sys.argv[1]; c = json.load(open(p)); c["fed_value_weight"] = 30.0; json.dump(c, open(p, "w"), indent=2)' \
    "$WORK/noisy_fed.tmp/config.json"
  mv "$WORK/noisy_fed.tmp" "$WORK/noisy_fed"
fi
[ -f "$WORK/model/model.safetensors" ] ||
  "$LLARVA" pretrain --init "$WORK/noisy_fed" \
    --data "$WORK/reach_train/annotations.json" "$WORK/reach_more/annotations.json" \
    "$WORK/reach_noisy/annotations.json" \
    --grounding "$WORK/reach_train/grounding.json" "$WORK/reach_more/grounding.json" \
    --grounding-share 0.3 --max-grad-norm 0 \
    --batch-size "$BATCH" --max-steps "$DENSE_STEPS" --lr 2e-4 --warmup 20 --checkpoint-every 100 \
    --no-augment --resume --out "$WORK/model"

# DAgger: the model plays fresh training scenes (`demos --executor`), and the expert's keyframe
# is recorded at every state it reaches. The records after a first keyframe, the frames after
# the model's own misses, train it further beside all the data before; each round plays from
# the last round's model and keeps every earlier round's records.
model="$WORK/model"
dagger=()
for round in $(seq 1 "$DAGGER_ROUNDS"); do
  played="$WORK/dagger$round"
  if [ ! -f "$played/retries.json" ]; then
    "$LLARVA" demos --task reach_target --control keyframe --episodes "$DAGGER_EPISODES" \
      --seed $((900000 + 3000 * (round - 1))) --executor "$model" --out "$played"
    python3 -c 'import json, sys; json.dump([r for r in json.load(open(sys.argv[1]))
      if not r["id"].endswith("_0")], open(sys.argv[2], "w"))' \
      "$played/annotations.json" "$played/retries.json"
  fi
  dagger+=("$played/retries.json")
  [ -f "$WORK/model_dagger$round/model.safetensors" ] ||
    "$LLARVA" pretrain --init "$model" \
      --data "$WORK/reach_train/annotations.json" "$WORK/reach_more/annotations.json" \
      "$WORK/reach_noisy/annotations.json" "${dagger[@]}" \
      --grounding "$WORK/reach_train/grounding.json" "$WORK/reach_more/grounding.json" \
      --grounding-share 0.3 --max-grad-norm 0 \
      --batch-size "$BATCH" --max-steps "$DAGGER_STEPS" --lr 2e-4 --warmup 20 \
      --checkpoint-every 100 --no-augment --resume --out "$WORK/model_dagger$round"
  model="$WORK/model_dagger$round"
done

# Binding: where does it point for each named sphere of the held-out frames?
cargo run --release -q -p llarva-research --example bc_probe -- "$model" \
  "$WORK/reach_heldout/grounding.json" "$HELD_OUT"
# The simulator's score in keyframe control, on the evaluation scenes, with the tries after a
# miss sampled (greedy, they go back to the spot they missed from: docs/training.md).
# shellcheck disable=SC2086
"$LLARVA" eval --sim --model "$model" --adapter none --task reach_target $EVAL --jobs 2 \
  --retry-temperature 1 --json "$WORK/eval_reach_target.json"
