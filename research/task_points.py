# Does a keyframe model point where each task's demo does, in the task's own context? For the
# first record of every held-out episode in a `llarva demos --control keyframe` folder:
# `llarva predict --json` on its frame with its instruction, then the pixel distance between
# the demo's first trace point more than 4 px from the gripper (for reach_target, the named
# sphere; for pick_and_lift, the block; for push_buttons, the first button) and the model's
# point of the same index, and how often the trace has the demo's length. Per
# task: records, median and p90 distance, share within 8 px, share of the demo's length.
#   python3 research/task_points.py LLARVA MODEL_DIR DEMOS_DIR [PER_TASK [ADAPTER]]   (no packages)
# ADAPTER is passed to `--adapter` (default `none`: the bare model; `by-task`: each task's own).
import json, re, subprocess, sys
from collections import defaultdict

llarva, model, root = sys.argv[1:4]
per_task = int(sys.argv[4]) if len(sys.argv) > 4 else 25
adapter = sys.argv[5] if len(sys.argv) > 5 else "none"
seen = defaultdict(int)
rows = defaultdict(list)
for r in json.load(open(f"{root}/annotations.json")):
    task, _, index = r["id"].rsplit("_", 2)
    if index != "0" or seen[task] >= per_task:
        continue
    seen[task] += 1
    human = r["conversations"][0]["value"]
    words = re.search(r'The task is "([^"]+)"', human).group(1)
    history = re.search(r"the previous \d+ steps are (\[\[.*?\]\])", human).group(1)
    run = subprocess.run([llarva, "predict", f"{root}/{r['image']}", "--task", words,
                          "--history", history, "--model", model, "--adapter", adapter, "--json"],
                         capture_output=True, text=True)
    if run.returncode != 0:
        sys.exit(f"{r['id']}: llarva predict failed: {run.stderr.strip()}")
    trace = json.loads(run.stdout).get("trace") or []
    demo = json.loads(re.search(r"The trajectory: (\[\[.*?\]\])",
                                r["conversations"][1]["value"]).group(1))
    far = [k for k, (x, y) in enumerate(demo) if ((x - demo[0][0]) ** 2 + (y - demo[0][1]) ** 2) ** 0.5 > 4]
    if not far or len(trace) <= far[0]:
        rows[task].append((float("inf"), len(trace) == len(demo)))
        continue
    (a, b), (c, d) = trace[far[0]], demo[far[0]]
    rows[task].append((((a - c) ** 2 + (b - d) ** 2) ** 0.5, len(trace) == len(demo)))

print(f"{'task':<15} records  first point off px p50 / p90  within 8 px  demo's length")
for task, found in rows.items():
    errors = sorted(e for e, _ in found)
    n = len(errors)
    print(f"{task:<15} {n:>7}  {errors[n // 2]:>10.1f} / {errors[min(n - 1, n * 9 // 10)]:<8.1f}"
          f"  {100 * sum(e <= 8 for e in errors) / n:>9.0f} %  {100 * sum(l for _, l in found) / n:>11.0f} %")
