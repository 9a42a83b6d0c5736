# A picture of a keyframe model's traces: for the first record of each task in a `llarva demos
# --control keyframe` folder (held-out scenes), `llarva predict --json` on its frame with its
# instruction (task words, history, keyframes taken), then the frame with the demo's trace in
# white and the model's in green, four tasks a row, each titled with the task, its words and
# the two end points' pixel distance.
#   python3 research/trace_panel.py LLARVA MODEL_DIR DEMOS_DIR OUT.png [SCALE [ADAPTER]]   (Pillow)
# ADAPTER is passed to `--adapter` (default `none`; `by-task`: each task's own adapter).
import json, re, subprocess, sys
from PIL import Image, ImageDraw

llarva, model, root, out = sys.argv[1:5]
scale = int(sys.argv[5]) if len(sys.argv) > 5 else 2
adapter = sys.argv[6] if len(sys.argv) > 6 else "none"
records = json.load(open(f"{root}/annotations.json"))
first = {}
for r in records:
    task = r["id"].rsplit("_", 2)[0]
    first.setdefault(task, r)


def trace_of(text):
    m = re.search(r"The trajectory: (\[\[.*?\]\])", text)
    return json.loads(m.group(1)) if m else []


tiles = []
for task, r in first.items():
    human = r["conversations"][0]["value"]
    words = re.search(r'The task is "([^"]+)"', human).group(1)
    history = re.search(r"the previous \d+ steps are (\[\[.*?\]\])", human).group(1)
    keyframe = re.search(r"(\d+) keyframes? taken", human)
    args = [llarva, "predict", f"{root}/{r['image']}", "--task", words, "--history", history,
            "--model", model, "--adapter", adapter, "--json"]
    if keyframe:
        args += ["--keyframe", keyframe.group(1)]
    run = subprocess.run(args, capture_output=True, text=True)
    if run.returncode != 0:
        sys.exit(f"{task}: llarva predict failed: {run.stderr.strip()}")
    answer = json.loads(run.stdout)
    predicted = answer.get("trace") or []
    demo = trace_of(r["conversations"][1]["value"])
    frame = Image.open(f"{root}/{r['image']}").convert("RGB")
    frame = frame.resize((frame.width * scale, frame.height * scale), Image.NEAREST)
    draw = ImageDraw.Draw(frame)
    for points, colour in ((demo, (255, 255, 255)), (predicted, (40, 220, 60))):
        xy = [((x + 0.5) * scale, (y + 0.5) * scale) for x, y in points]
        if len(xy) > 1:
            draw.line(xy, fill=colour, width=2)
        for x, y in xy:
            draw.ellipse([x - 3, y - 3, x + 3, y + 3], outline=colour, width=1)
    end = ""
    if demo and predicted:
        (a, b), (c, d) = demo[-1], predicted[-1]
        end = f", end {((a - c) ** 2 + (b - d) ** 2) ** 0.5:.1f} px off"
    tile = Image.new("RGB", (frame.width, frame.height + 30), "white")
    tile.paste(frame, (0, 30))
    text = ImageDraw.Draw(tile)
    text.text((4, 2), f"{task}: {len(predicted)} points, demo {len(demo)}{end}", fill="black")
    text.text((4, 15), words[: frame.width // 6], fill="black")
    tiles.append(tile)
    print(f"{task}: demo {demo}\n  model {predicted}")

w, h = tiles[0].size
cols = 4
rows = (len(tiles) + cols - 1) // cols
panel = Image.new("RGB", (w * cols, h * rows), "white")
for i, tile in enumerate(tiles):
    panel.paste(tile, ((i % cols) * w, (i // cols) * h))
panel.save(out)
print(f"wrote {out}")
