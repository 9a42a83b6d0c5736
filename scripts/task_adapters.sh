#!/usr/bin/env bash
# Step 2 per task (issue 39): one LoRA adapter per task on a pre-trained keyframe model, each
# trained on that task's own keyframe records, written to MODEL/adapters/<task>/, and the
# model's `default_adapter` set to `by-task` so that `llarva eval` and `llarva predict` answer
# each instruction with its task's adapter (llarva_model::TaskAdapters). The adapters of
# models/llarva-kf8 came from this recipe (docs/training.md, "Step 2 per task").
#
#   scripts/task_adapters.sh MODEL DEMOS...     # DEMOS: `llarva demos --control keyframe` folders
#   STEPS=2 BATCH=2 scripts/task_adapters.sh /tmp/model-copy target/eight-task-model/clean   # smoke
#
# Environment: LLARVA (the binary; built when unset), TASKS (comma-separated; default: every task
# the demos hold), STEPS (optimizer steps a task; 150), BATCH (32), LR (1e-3), RANK (16), ALPHA
# (32), WORK (target/task-adapters: the runs, resumable). A task whose adapter exists is skipped.
# Needs python3 (the per-task record files).
set -euo pipefail
cd "$(dirname "$0")/.."

if [ $# -lt 2 ]; then
  echo "usage: $0 MODEL DEMOS... (see the comments at the top)" >&2
  exit 2
fi
MODEL=$1
shift
STEPS=${STEPS:-150}; BATCH=${BATCH:-32}; LR=${LR:-1e-3}; RANK=${RANK:-16}; ALPHA=${ALPHA:-32}
WORK=${WORK:-target/task-adapters}
if [ -z "${LLARVA:-}" ]; then
  cargo build --release -p llarva-cli
  LLARVA=target/release/llarva
fi
[ -f "$MODEL/model.safetensors" ] || { echo "$MODEL holds no model.safetensors" >&2; exit 2; }

# Each demos folder's records of each task, in a file beside its annotations.json (the images
# are named relative to that folder): task_<task>.json.
for demos in "$@"; do
  [ -f "$demos/annotations.json" ] || { echo "$demos holds no annotations.json" >&2; exit 2; }
  python3 - "$demos" <<'PY'
import collections, json, sys
folder = sys.argv[1]
by_task = collections.defaultdict(list)
for record in json.load(open(f"{folder}/annotations.json")):
    by_task[record["id"].rsplit("_", 2)[0]].append(record)
for task, records in by_task.items():
    json.dump(records, open(f"{folder}/task_{task}.json", "w"))
PY
done
if [ -z "${TASKS:-}" ]; then
  TASKS=$(for demos in "$@"; do ls "$demos"/task_*.json; done | sed 's|.*/task_||; s|\.json$||' | sort -u | paste -sd, -)
fi

mkdir -p "$WORK" "$MODEL/adapters"
for task in ${TASKS//,/ }; do
  dest="$MODEL/adapters/$task"
  [ -f "$dest/adapter_model.safetensors" ] && { echo "$task: $dest exists, skipped"; continue; }
  data=()
  for demos in "$@"; do [ -f "$demos/task_$task.json" ] && data+=("$demos/task_$task.json"); done
  [ ${#data[@]} -gt 0 ] || { echo "no demos of $task in $*" >&2; exit 2; }
  echo "$task: ${data[*]}"
  "$LLARVA" fine-tune --base "$MODEL" --data "${data[@]}" --lora-r "$RANK" --lora-alpha "$ALPHA" \
    --batch-size "$BATCH" --max-steps "$STEPS" --lr "$LR" --warmup $((STEPS < 20 ? 1 : 20)) \
    --checkpoint-every 50 --no-augment --resume --out "$WORK/$task"
  # The adapter and what it was trained with; not the run's checkpoints.
  rm -rf "$dest.tmp" && mkdir -p "$dest.tmp"
  for file in adapter_config.json adapter_model.safetensors normalization.json llarva_prompt.json \
    training.json train_log.jsonl val_log.jsonl; do
    [ -f "$WORK/$task/$file" ] && cp "$WORK/$task/$file" "$dest.tmp/"
  done
  mv "$dest.tmp" "$dest"
done
echo by-task > "$MODEL/default_adapter"
echo "adapters in $MODEL/adapters; default_adapter: by-task"
