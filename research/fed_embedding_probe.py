# Does the image embedding an action is fed say the target's height? Reads two files written by
# `cargo run --release -p llarva-research --example height_probe -- MODEL OUT.jsonl DATA...`
# (training scenes, held-out scenes) and prints, on the held-out ones: a ridge fit of the height
# on the fed token's embedding (fitted on the training scenes), the same fit of the target's
# pixel column, row and pixel count, and, for a model with the fed-value directions, how well
# their height component follows the demo's (normalised as the model writes it).
#   python3 research/fed_embedding_probe.py TRAIN.jsonl HELD_OUT.jsonl MODEL_DIR   (numpy)
import json, sys
import numpy as np

def load(path):
    rows = [json.loads(line) for line in open(path)]
    x = np.array([r['features'] for r in rows])
    t = np.array([[r['z'], r['x'], r['y'], r['pixels']] for r in rows])
    fed = [r.get('fed') for r in rows]
    return x, t, fed

x, t, _ = load(sys.argv[1])
xe, te, fed = load(sys.argv[2])
mu, sd = x.mean(0), x.std(0) + 1e-6
a = np.hstack([(x - mu) / sd, np.ones((len(x), 1))])
ae = np.hstack([(xe - mu) / sd, np.ones((len(xe), 1))])
for k, name in enumerate(['height (m)', 'pixel column', 'pixel row', 'pixel count']):
    w = np.linalg.solve(a.T @ a + np.eye(a.shape[1]), a.T @ t[:, k])
    p = ae @ w
    r2 = 1 - np.var(p - te[:, k]) / np.var(te[:, k])
    extra = f', median error {100 * np.median(np.abs(p - te[:, k])):.1f} cm' if k == 0 else ''
    print(f'{name}: ridge R2 {r2:.2f} on {len(xe)} held-out scenes{extra}')
print(f'height spread: {100 * te[:, 0].std():.1f} cm (std)')
if all(f is not None for f in fed):
    stats = json.load(open(f'{sys.argv[3]}/normalization.json'))['robots']
    actions = next(iter(stats.values()))['actions']
    offset, scale = actions['mean'][2], actions['std'][2]
    read = np.array(fed)[:, 2]
    want = (te[:, 0] - offset) / scale
    print(f'fed-value height: correlation {np.corrcoef(read, want)[0, 1]:.2f}, '
          f'median error {100 * scale * np.median(np.abs(read - want)):.1f} cm')
