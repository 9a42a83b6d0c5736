# How close is a model's first keyframe, as `llarva predict` writes it from the frame and the
# instruction, to the demo's? On the first record of each episode of a `llarva demos --task
# reach_target --control keyframe` folder: the 3-D error (the share within reach_target's 4 cm
# success radius is what a first try alone would score) and the written height's error.
#   python3 research/first_keyframe.py MODEL_DIR DEMOS_DIR [N] [LLARVA]   (numpy)
import json, re, subprocess, sys
import numpy as np
model, root = sys.argv[1], sys.argv[2]
n = int(sys.argv[3]) if len(sys.argv) > 3 else 200
llarva = sys.argv[4] if len(sys.argv) > 4 else 'target/release/llarva'
records = [r for r in json.load(open(f'{root}/annotations.json')) if r['id'].endswith('_0')][:n]
errors, heights = [], []
for r in records:
    question, answer = r['conversations'][0]['value'], r['conversations'][1]['value']
    task = re.search(r'The task is "([^"]+)"', question).group(1)
    history = re.search(r'previous \d+ steps are (\[\[.*?\]\])\.', question).group(1)
    out = subprocess.run([llarva, 'predict', f"{root}/{r['image']}", '--task', task, '--history',
                          history, '--model', model, '--adapter', 'none', '--json'],
                         capture_output=True, text=True, check=True)
    got = np.array(json.loads(out.stdout)['actions'][0][:3])
    want = np.array(json.loads(answer.split('step: ')[1])[:3])
    errors.append(np.linalg.norm(got - want))
    heights.append(got[2] - want[2])
e, z = np.array(errors), np.array(heights)
print(f'{model}: {len(e)} first keyframes: 3-D error {100 * np.median(e):.2f} cm median, '
      f'{100 * np.mean(e < 0.04):.0f} % within 4 cm; height error {100 * np.median(np.abs(z)):.2f} cm '
      f'median (mean signed {100 * np.mean(z):+.2f} cm)')
