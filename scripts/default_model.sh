#!/usr/bin/env bash
# Regenerates the demos and retrains the default model (llarva-tiny) from a seed: step 1
# pre-training on a mix of robots, control modes and tasks, then the step-2 LoRA adapters,
# then the keyframe model (the default adapter: `llarva train-keyframes`, which makes its own
# data in the simulator), then copies the result into models/llarva-tiny.
#
#   scripts/default_model.sh              # the full run (hours on 2 cores)
#   SCALE=smoke scripts/default_model.sh  # the same pipeline at a toy size, in minutes
#   BASE=0 ADAPTERS=keyframe scripts/default_model.sh  # only the keyframe model (about 8 min a network)
#
# Environment: SCALE (full | smoke), SEED (0 to 9; demo scenes stay below the evaluation
# seeds, which start at 1 000 000), WORK (target/default-model), SHIP (1: copy into
# models/llarva-tiny; 0: leave the result in $WORK), LLARVA (the binary; built when unset),
# ADAPTERS (which step-2 adapters to train: "rlbench chunks"), ORDER (actions-first |
# trace-first: which part of the answer the model writes first), VISION (1: pre-train the
# vision encoder on trace points first, `llarva image-bc --trace-only`, and start step 1 from
# it; default 0), BASELINE (1: also train the image-only behaviour-cloning baseline on the
# RLBench-style set, into $WORK/baselines/image-bc; default 1), NOISE (the demos' `--noise`:
# the expert's commands executed with correlated noise of this many rad/s, its clean commands
# recorded; default 0), FREEZE (1, with VISION=1: step 1 keeps that encoder frozen,
# `--freeze-vision`; default 0), TASK_WORDS (1, with VISION=1: step 0 reads the task's words,
# so its trace target says which object; default 0), GROUNDING (1, with VISION=1: step 0
# learns where every named object is seen, `llarva image-bc --grounding` on the demos'
# grounding.json, with attention readouts and the pointing loss; default 0), POINTING (the
# weight of the decoder's pointing loss in step 1, `--pointing-weight`: the first answer state
# learns the patch where the trace ends; kept by the step-2 adapters; default 0), BASE (0:
# skip the demos, step 0, step 1 and the LoRA adapters, and ship only the keyframe model;
# default 1), KF_KEYFRAMES, KF_STEPS, KF_BATCH (the keyframe model's training keyframes per
# task, steps and batch; by SCALE: 6 000, 5 000 and 16 in full), KF_MEMBERS (keyframe networks
# trained with seeds KF_SEED, KF_SEED + 1, ... that answer as one ensemble; default 2, about 8
# minutes each on 2 cores), KF_SEED (default 2: the shipped release 9 is seeds 2 and 3), KF_HEIGHT (1: the
# keyframe networks read mid-air keyframes as heights above the table along the camera's rays,
# `--height-reading`; default 1), KF_WEIGHTS (their `--task-weights`; default release 9's:
# reach_target and destack drawn at 0.5, push, slide, stack and put at 2, the others at 1).
# Every step is skipped when its output exists, so an interrupted run continues where it
# stopped (training steps resume from their checkpoints).
set -euo pipefail
cd "$(dirname "$0")/.."

SCALE=${SCALE:-full}
SEED=${SEED:-0}
if (( SEED < 0 || SEED > 9 )); then echo "SEED must be 0 to 9" >&2; exit 2; fi
WORK=${WORK:-target/default-model}
SHIP=${SHIP:-1}
# The release's K: traces of K to 2K - 1 points. 16 keeps h = 16, n = 16 records inside the
# context and the answers short.
TRACE_POINTS=${TRACE_POINTS:-16}
# Actions first: the policy stops decoding after them (half the latency of a trace-first
# answer); the trace still trains as an auxiliary target.
ORDER=${ORDER:-actions-first}
ADAPTERS=${ADAPTERS:-rlbench chunks keyframe}
BASE=${BASE:-1}
VISION=${VISION:-0}
BASELINE=${BASELINE:-1}
NOISE=${NOISE:-0}
FREEZE=${FREEZE:-0}
TASK_WORDS=${TASK_WORDS:-0}
GROUNDING=${GROUNDING:-0}
POINTING=${POINTING:-0}
KF_MEMBERS=${KF_MEMBERS:-2}
KF_HEIGHT=${KF_HEIGHT:-1}
KF_SEED=${KF_SEED:-2}
# Release 9's draws (the smoke scale trains two tasks and draws them alike).
KF_WEIGHTS_FULL=reach_target=0.5,destack=0.5,push_buttons=2,slide_block=2,stack_blocks=2,put_in_drawer=2

case "$SCALE" in
  full)
    CONFIG=tiny; IMAGE=128
    PRE_EPISODES=12        # per task, robot and control mode: 8 x 2 x 3 x 12 = 576 episodes
    FT_EPISODES=100        # per task, the paper's RLBench setting
    CHUNK_EPISODES=50      # per task for the h=16, n=16 adapter
    # Sized for about an hour of pre-training and half an hour per adapter at about
    # 5 samples/s: under one pass over the frames, so every batch is new data (consecutive
    # frames of an episode are near duplicates) and no image augmentation is needed.
    PRE_EPOCHS=1; FT_EPOCHS=1; BATCH=8; EVERY=250
    PRE_LIMIT=(--max-steps 2000 --no-augment)
    FT_LIMIT=(--max-steps 1000 --no-augment)
    # The image-to-action regressors (vision pre-training, the baseline) run at about
    # 35 samples/s: 700 steps of 32 in about 11 minutes.
    BC_BATCH=32; BC_LIMIT=(--max-steps 700 --trace-points 8)
    # The keyframe model: about 7 minutes of data on 2 threads, then about 0.7 s a step.
    # With the episode's first frame as a second input (`--first-frame`): what the arm hides
    # later (pick_and_lift's target sphere) is seen there.
    KF_WEIGHTS=${KF_WEIGHTS-$KF_WEIGHTS_FULL}
    KF=(--task all --keyframes-per-task "${KF_KEYFRAMES:-6000}" --steps "${KF_STEPS:-5000}"
        --batch-size "${KF_BATCH:-16}" --checkpoint-every 250 --first-frame)
    ;;
  smoke)
    CONFIG=micro; IMAGE=32
    PRE_EPISODES=1; FT_EPISODES=2; CHUNK_EPISODES=1
    PRE_EPOCHS=1; FT_EPOCHS=1; BATCH=8; EVERY=20
    PRE_LIMIT=(--max-steps 30); FT_LIMIT=(--max-steps 30)
    BC_BATCH=8; BC_LIMIT=(--max-steps 10 --trace-points 4)
    KF_WEIGHTS=${KF_WEIGHTS-}
    KF=(--task reach_target,pick_and_lift --keyframes-per-task "${KF_KEYFRAMES:-12}"
        --steps "${KF_STEPS:-6}" --batch-size "${KF_BATCH:-4}" --checkpoint-every 3 --first-frame)
    SHIP=0
    ;;
  *) echo "SCALE must be full or smoke, not $SCALE" >&2; exit 2 ;;
esac

if [[ -z "${LLARVA:-}" ]]; then
  cargo build --release -p llarva-cli
  LLARVA=target/release/llarva
fi
mkdir -p "$WORK"
log() { printf '\n== %s (%s)\n' "$*" "$(date -u +%H:%M:%S)"; }
timed() { local start=$SECONDS; "$@"; echo "   took $((SECONDS - start)) s"; }

demos() { # OUT ARGS...
  local out=$1; shift
  if [[ -f "$out/annotations.json" ]]; then return; fi
  rm -rf "$out"
  timed "$LLARVA" demos --image-size "$IMAGE" --trace-points "$TRACE_POINTS" --noise "$NOISE" \
    --out "$out" "$@"
}

train() { # COMMAND OUT ARGS... (ARGS end with the step limits)
  local command=$1 out=$2; shift 2
  if [[ -f "$out/training.json" ]]; then return; fi
  local resume=()
  if [[ -d "$out/checkpoints/last" ]]; then resume=(--resume); fi
  timed "$LLARVA" "$command" --out "$out" --seed "$SEED" --batch-size "${TRAIN_BATCH:-$BATCH}" \
    --checkpoint-every "$EVERY" "${resume[@]}" "$@"
}

if [[ "$BASE" == 1 ]]; then
# Step 1 data: every task, both robots, three control modes, h = 5, n = 1, with traces.
log "pre-training demos"
# Each robot and control mode gets scenes of its own (seed blocks 1 000 apart).
PRE_DATA=()
block=0
for robot in franka sawyer; do
  for control in "joint velocity" "delta joint position" "delta end-effector"; do
    out="$WORK/data/pretrain/$robot-${control// /-}"
    demos "$out" --task all --robot "$robot" --control "$control" \
      --episodes "$PRE_EPISODES" --seed $((SEED * 10000 + block * 1000))
    PRE_DATA+=("$out/annotations.json")
    block=$((block + 1))
  done
done

# Step 2 data, on scenes the pre-training never saw.
log "fine-tuning demos"
if [[ " $ADAPTERS " == *" rlbench "* ]]; then
  demos "$WORK/data/rlbench" --task all --episodes "$FT_EPISODES" --seed $((100000 + SEED * 10000))
fi
if [[ " $ADAPTERS " == *" chunks "* ]]; then
  demos "$WORK/data/chunks" --task pick_and_lift,stack_blocks,destack \
    --control "delta joint position" --history 16 --steps 16 --episodes "$CHUNK_EPISODES" \
    --seed $((200000 + SEED * 10000))
fi

INIT=()
WORDS=()
if [[ "$TASK_WORDS" == 1 ]]; then WORDS=(--task-words); fi
if [[ "$VISION" == 1 && "$GROUNDING" == 1 ]]; then
  log "step 0: vision pre-training on where each named object is"
  # docs/training.md, "Grounding: where is the named object?"
  TRAIN_BATCH=$BC_BATCH train image-bc "$WORK/vision" --config "$CONFIG" --grounding \
    --attention-heads 4 --pointing-weight 1 "${BC_LIMIT[@]}" \
    --data "${PRE_DATA[@]/annotations.json/grounding.json}"
  INIT=(--vision-init "$WORK/vision")
  if [[ "$FREEZE" == 1 ]]; then INIT+=(--freeze-vision); fi
elif [[ "$VISION" == 1 ]]; then
  log "step 0: vision pre-training on trace points"
  # Pooled: the encoder must write where things are into its features, which the decoder's
  # attention can read (docs/training.md, "Does the model look at the image?").
  TRAIN_BATCH=$BC_BATCH train image-bc "$WORK/vision" --config "$CONFIG" --trace-only --pooled \
    "${WORDS[@]}" "${BC_LIMIT[@]}" --data "${PRE_DATA[@]}"
  INIT=(--vision-init "$WORK/vision")
  if [[ "$FREEZE" == 1 ]]; then INIT+=(--freeze-vision); fi
elif [[ "$FREEZE" == 1 || "$TASK_WORDS" == 1 || "$GROUNDING" == 1 ]]; then
  echo "FREEZE, TASK_WORDS and GROUNDING apply to step 0: set VISION=1 too" >&2
  exit 2
fi

log "step 1: pre-training"
train pretrain "$WORK/base" --config "$CONFIG" --answer-order "$ORDER" --epochs "$PRE_EPOCHS" \
  --pointing-weight "$POINTING" "${INIT[@]}" "${PRE_LIMIT[@]}" --data "${PRE_DATA[@]}"

for a in $ADAPTERS; do
  case "$a" in
    rlbench) log "step 2: the eight-task adapter (Franka, joint velocity, h = 5, n = 1)" ;;
    chunks) log "step 2: the chunked adapter (delta joint position, h = 16, n = 16)" ;;
    keyframe) continue ;;
    *) echo "unknown adapter $a (rlbench, chunks, keyframe)" >&2; exit 2 ;;
  esac
  train fine-tune "$WORK/adapters/$a" --base "$WORK/base" --epochs "$FT_EPOCHS" \
    "${FT_LIMIT[@]}" --data "$WORK/data/$a/annotations.json"
done

if [[ "$BASELINE" == 1 && " $ADAPTERS " == *" rlbench "* ]]; then
  log "baseline: image-only behaviour cloning on the eight-task set"
  TRAIN_BATCH=$BC_BATCH train image-bc "$WORK/baselines/image-bc" --config "$CONFIG" \
    "${BC_LIMIT[@]}" --data "$WORK/data/rlbench/annotations.json"
fi

fi # BASE

if [[ " $ADAPTERS " == *" keyframe "* ]]; then
  log "the keyframe model (end-effector keyframe control, the default adapter)"
  out="$WORK/adapters/keyframe"
  # Member 0 in the folder itself (seed KF_SEED), member i in seed<KF_SEED+i>/; with
  # more than one, keyframe_ensemble.json names them (docs/formats.md).
  members=(".")
  if [[ "$KF_HEIGHT" == 1 ]]; then KF+=(--height-reading); fi
  if [[ -n "$KF_WEIGHTS" ]]; then KF+=(--task-weights "$KF_WEIGHTS"); fi
  for (( i = 0; i < KF_MEMBERS; i++ )); do
    m="$out"; s=$(( KF_SEED + i ))
    if (( i > 0 )); then m="$out/seed$s"; members+=("seed$s"); fi
    if [[ ! -f "$m/keyframe_model.safetensors" ]]; then
      resume=()
      if [[ -d "$m/checkpoints/last" ]]; then resume=(--resume); fi
      timed "$LLARVA" train-keyframes --out "$m" --seed "$s" "${KF[@]}" "${resume[@]}"
    fi
  done
  if (( KF_MEMBERS > 1 )); then
    list=$(printf '"%s", ' "${members[@]}")
    echo "{\"members\": [${list%, }]}" > "$out/keyframe_ensemble.json"
  else
    rm -f "$out/keyframe_ensemble.json"
  fi
  if [[ "$SCALE" == smoke ]]; then
    # The folder loads and drives the simulator, as one model or as the ensemble.
    "$LLARVA" eval --sim --model "$out" --task reach_target --episodes 1 --seeds 1
  fi
fi

if [[ "$SHIP" == 1 ]]; then
  log "shipping into models/llarva-tiny"
  dest=models/llarva-tiny
  mkdir -p "$dest/adapters"
  if [[ "$BASE" == 1 ]]; then
  for f in config.json model.safetensors tokenizer.json normalization.json llarva_prompt.json \
           loss_curve.png training.json; do
    cp "$WORK/base/$f" "$dest/$f"
  done
  fi
  for a in $ADAPTERS; do
    if [[ "$a" == keyframe ]]; then
      rm -rf "$dest/adapters/keyframe"
      mkdir -p "$dest/adapters/keyframe"
      for f in keyframe_config.json keyframe_model.safetensors keyframe_training.json \
               llarva_prompt.json; do
        cp "$WORK/adapters/keyframe/$f" "$dest/adapters/keyframe/$f"
      done
      for (( i = 1; i < KF_MEMBERS; i++ )); do
        m="seed$(( KF_SEED + i ))"
        mkdir -p "$dest/adapters/keyframe/$m"
        for f in keyframe_config.json keyframe_model.safetensors keyframe_training.json; do
          cp "$WORK/adapters/keyframe/$m/$f" "$dest/adapters/keyframe/$m/$f"
        done
      done
      if [[ -f "$WORK/adapters/keyframe/keyframe_ensemble.json" ]]; then
        cp "$WORK/adapters/keyframe/keyframe_ensemble.json" "$dest/adapters/keyframe/"
      fi
      continue
    fi
    mkdir -p "$dest/adapters/$a"
    for f in adapter_config.json adapter_model.safetensors normalization.json \
             llarva_prompt.json loss_curve.png training.json; do
      cp "$WORK/adapters/$a/$f" "$dest/adapters/$a/$f"
    done
  done
  # predict and eval apply the keyframe model (else the eight-task adapter) unless --adapter
  # says otherwise.
  if [[ " $ADAPTERS " == *" keyframe "* ]]; then echo keyframe > "$dest/default_adapter";
  elif [[ " $ADAPTERS " == *" rlbench "* ]]; then echo rlbench > "$dest/default_adapter"; fi
  du -sh "$dest"
fi
log "done: $WORK"
