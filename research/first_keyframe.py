# How close is a model's keyframe, as `llarva predict` writes it from the frame and the
# instruction, to the demo's? On the first record of each episode of a `llarva demos --task
# reach_target --control keyframe` folder: the 3-D error (the share within reach_target's 4 cm
# success radius is what a first try alone would score) and the written height's error. With
# --retries, on the records after the first instead (a `llarva demos --noise` folder has them:
# the frames after a keyframe that missed, the gripper near the target), beside how far the
# gripper is from the demo's keyframe there.
#   python3 research/first_keyframe.py MODEL_DIR DEMOS_DIR [N] [LLARVA] [--retries]   (numpy)
import argparse, json, re, subprocess
import numpy as np
p = argparse.ArgumentParser()
p.add_argument('model')
p.add_argument('root')
p.add_argument('n', nargs='?', type=int, default=200)
p.add_argument('llarva', nargs='?', default='target/release/llarva')
p.add_argument('--retries', action='store_true', help='the records after each episode\'s first')
a = p.parse_args()
records = [r for r in json.load(open(f'{a.root}/annotations.json'))
           if r['id'].endswith('_0') != a.retries][:a.n]
if not records:
    raise SystemExit(f'{a.root}/annotations.json has no such records')
errors, heights, gripper, depths = [], [], [], []
for r in records:
    question, answer = r['conversations'][0]['value'], r['conversations'][1]['value']
    task = re.search(r'The task is "([^"]+)"', question).group(1)
    history = re.search(r'previous \d+ steps are (\[\[.*?\]\])\.', question).group(1)
    out = subprocess.run([a.llarva, 'predict', f"{a.root}/{r['image']}", '--task', task, '--history',
                          history, '--model', a.model, '--adapter', 'none', '--json'],
                         capture_output=True, text=True, check=True)
    got = np.array(json.loads(out.stdout)['actions'][0][:3])
    want = np.array(json.loads(answer.split('step: ')[1])[:3])
    errors.append(np.linalg.norm(got - want))
    heights.append(got[2] - want[2])
    grip = np.array(json.loads(history)[-1][:3])
    gripper.append(np.linalg.norm(grip - want))
    episode = json.load(open(f"{a.root}/{r['image'].split('/front_rgb/')[0]}/episode.json"))
    axis = np.array(episode['camera']['rotation'])[2]
    # Depths along the camera's axis, relative to the demo's keyframe: the gripper's, the model's.
    depths.append(((grip - want) @ axis, (got - want) @ axis))
e, z, g = np.array(errors), np.array(heights), np.array(gripper)
which = 'later keyframes (after a miss)' if a.retries else 'first keyframes'
print(f'{a.model}: {len(e)} {which}: 3-D error {100 * np.median(e):.2f} cm median, '
      f'{100 * np.mean(e < 0.04):.0f} % within 4 cm; height error {100 * np.median(np.abs(z)):.2f} cm '
      f'median (mean signed {100 * np.mean(z):+.2f} cm)'
      + (f'; the gripper {100 * np.median(g):.2f} cm from the demo\'s keyframe' if a.retries else ''))
if a.retries:
    dg, dp = np.array(depths).T
    moved = np.mean(np.sign(dp - dg) == -np.sign(dg))
    print(f'along the camera\'s axis: the gripper {100 * np.median(np.abs(dg)):.2f} cm off, the keyframe '
          f'{100 * np.median(np.abs(dp)):.2f} cm (median); keyframe error against the gripper\'s: slope '
          f'{np.polyfit(dg, dp, 1)[0]:.2f}, correlation {np.corrcoef(dg, dp)[0, 1]:.2f}; '
          f'{100 * moved:.0f} % moved from the gripper towards the target')
