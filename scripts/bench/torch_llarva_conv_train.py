#!/usr/bin/env python3
"""PyTorch peer of `llarva bench --train`'s llarva-tiny-conv figure
(llarva-model/src/bench/conv.rs): the training step of the LLARVA keyframe model that points,
`llarva pretrain --config llarva-tiny-conv` with the fed-value loss of the real runs
(/work/runs/p13/config.json), layer for layer, with an equal parameter count (4 125 664).
- The convolutional tower (llarva-model/src/conv_tower.rs): RGB and two coordinate channels
  (x, y from -1 to 1 at the pixel centres) of a 128 px image through three stages of 32, 64
  and 128 channels, each a 3x3 convolution of stride 2 and one of stride 1 (padding 1, with
  bias), each followed by BatchNorm (batch statistics: training) and ReLU: 16 x 16 image
  tokens, 128 wide, row-major.
- The mlp2x_gelu projector 128->256->256 (erf GELU) and llarva-tiny's Llama decoder (256
  wide, 4 layers, 8 query / 4 KV heads, RoPE theta 1e4, SwiGLU 704, RMSNorm 1e-5, untied
  1473-token head), in plain modules with F.scaled_dot_product_attention, as in
  ../shared/bench/torch_llarva_train.py.
- The pointing head: query and key maps 256->64 without bias; the scores of the 256 image
  tokens' decoder states from the state before each written point, scaled by 1/8.
- The fed-value head: 8 fixed orthonormal directions of the image embedding (a buffer, not
  trained).
Each sequence (the layout flags, which `llarva bench --train` passes from its own batch):
<s>, the image token's 256 features, the rest of the prompt, the answer; the embedding of the
image token each written point names is added to the point's first token, and that of the
action's point to each of the action's tokens (teacher forcing, as llarva's loss does). The
loss, as Llarva::loss: next-token cross-entropy on the answer tokens the pointing head does
not write (lm_head run there only), the three-digit tokens' targets a Gaussian of sigma 30 over
1 000 number tokens; plus the pointing cross-entropy against a Gaussian of 6 px over the
token centres (weight 1); plus 30 x the fed-value squared error (summed over the action's
values, averaged over the actions). AdamW (lr 1e-4, weight decay 0, betas 0.9/0.999, eps
1e-8), no clipping (the global gradient norm is still computed, as llarva's Trainer does), batch
32, random images and tokens of the right shapes, the same batch every step (building the
examples is not timed). Prints the median ms/step and samples/s over a timed window after
warm-up; compare with `llarva bench --train` on the same machine in the same run.
OMP_WAIT_POLICY defaults to PASSIVE here (set it to override): on a 2-core machine shared with
other work, OpenMP's spinning waits made 2-thread steps several times slower.
Needs `python3 -m venv /tmp/torch-bench && /tmp/torch-bench/bin/pip install torch`."""
import argparse, math, os, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads OpenMP; see the header
import torch
import torch.nn as nn
import torch.nn.functional as F


def pairs(text, n):                        # "3:3,7:3" -> [(3, 3), (7, 3)]
    out = [tuple(int(v) for v in item.split(":")) for item in text.split(",") if item]
    if any(len(t) != n for t in out):
        raise SystemExit(f"each item of {text!r} needs {n} numbers joined by ':'")
    return out


p = argparse.ArgumentParser()
p.add_argument("--threads", type=int, default=os.cpu_count())
p.add_argument("--seconds", type=float, default=60.0, help="timed window")
p.add_argument("--warmup", type=int, default=2, help="untimed steps first")
p.add_argument("--batch", type=int, default=32)
p.add_argument("--prompt", type=int, default=166, help="prompt tokens, <s> and the image token included")
p.add_argument("--answer", type=int, default=39, help="answer tokens, </s> included")
p.add_argument("--points", default="3:3,7:3", help="written points: first answer token:tokens written, ...")
p.add_argument("--actions", default="17:37:1", help="actions at points: first token:end token:point, ...")
p.add_argument("--smoothed", default="18,21,24", help="answer tokens with number-smoothed targets")
p.add_argument("--action-values", type=int, default=7)
a = p.parse_args()
torch.set_num_threads(a.threads)
torch.manual_seed(0)

VOCAB, D, LAYERS, HEADS, KV, FFN, THETA = 1473, 256, 4, 8, 4, 704, 10000.0
IMAGE, CHANNELS, SIDE = 128, (32, 64, 128), 16
TOKENS = SIDE * SIDE                        # 256 image tokens
POINT_W, ACTION_DIM = 64, 8
SMOOTH_SIGMA, POINT_SIGMA = 30.0, 6.0 / IMAGE
POINT_WEIGHT, FED_WEIGHT = 1.0, 30.0
DIGITS = torch.arange(300, 1300)            # stand-ins for the 1 000 three-digit tokens
B, PROMPT, ANSWER = a.batch, a.prompt, a.answer
POINTS, ACTIONS = pairs(a.points, 2), pairs(a.actions, 3)
SMOOTHED = [int(v) for v in a.smoothed.split(",") if v]
IMAGE_AT = 1                                # the image token's index in the prompt
FIRST = PROMPT - 1 + TOKENS                 # answer token j at position FIRST + j
POSITIONS = FIRST + ANSWER


class ConvTower(nn.Module):
    def __init__(self):
        super().__init__()
        layers, c_in = [], 5
        for c_out in CHANNELS:
            for stride, cin in ((2, c_in), (1, c_out)):
                layers += [nn.Conv2d(cin, c_out, 3, stride, 1), nn.BatchNorm2d(c_out), nn.ReLU()]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        at = (2 * torch.arange(IMAGE, dtype=torch.float32) + 1) / IMAGE - 1
        y, x = torch.meshgrid(at, at, indexing="ij")
        self.register_buffer("coords", torch.stack([x, y]).unsqueeze(0), persistent=False)

    def forward(self, images):
        x = torch.cat([images, self.coords.expand(images.shape[0], -1, -1, -1)], 1)
        return self.layers(x).flatten(2).transpose(1, 2)   # (b, 256, 128), row-major


def rope(x, cos, sin):                     # rotate-half RoPE, as candle's rope / HF Llama
    x1, x2 = x.chunk(2, -1)
    return x * cos + torch.cat([-x2, x1], -1) * sin


class DecoderLayer(nn.Module):
    def __init__(self):
        super().__init__()
        hd = D // HEADS
        self.n1, self.n2 = nn.RMSNorm(D, eps=1e-5), nn.RMSNorm(D, eps=1e-5)
        self.q, self.o = nn.Linear(D, D, bias=False), nn.Linear(D, D, bias=False)
        self.k, self.v = nn.Linear(D, KV * hd, bias=False), nn.Linear(D, KV * hd, bias=False)
        self.gate, self.up = nn.Linear(D, FFN, bias=False), nn.Linear(D, FFN, bias=False)
        self.down = nn.Linear(FFN, D, bias=False)

    def forward(self, x, cos, sin):
        b, t, _ = x.shape
        h = self.n1(x)
        q = rope(self.q(h).view(b, t, HEADS, -1).transpose(1, 2), cos, sin)
        k = rope(self.k(h).view(b, t, KV, -1).transpose(1, 2), cos, sin)
        v = self.v(h).view(b, t, KV, -1).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True, enable_gqa=True)
        x = x + self.o(y.transpose(1, 2).reshape(b, t, D))
        h = self.n2(x)
        return x + self.down(F.silu(self.gate(h)) * self.up(h))


class Llama(nn.Module):
    def __init__(self):
        super().__init__()
        hd = D // HEADS
        self.embed = nn.Embedding(VOCAB, D)
        self.layers = nn.ModuleList(DecoderLayer() for _ in range(LAYERS))
        self.norm = nn.RMSNorm(D, eps=1e-5)
        self.lm_head = nn.Linear(D, VOCAB, bias=False)
        inv = 1.0 / THETA ** (torch.arange(0, hd, 2, dtype=torch.float32) / hd)
        f = torch.outer(torch.arange(POSITIONS, dtype=torch.float32), inv)
        self.register_buffer("cos", torch.cat([f.cos(), f.cos()], -1), persistent=False)
        self.register_buffer("sin", torch.cat([f.sin(), f.sin()], -1), persistent=False)

    def forward(self, x):
        t = x.shape[1]
        for layer in self.layers:
            x = layer(x, self.cos[:t], self.sin[:t])
        return self.norm(x)


class PointingModel(nn.Module):
    def __init__(self):
        super().__init__()
        self.tower = ConvTower()
        self.proj1, self.proj2 = nn.Linear(CHANNELS[-1], D), nn.Linear(D, D)
        self.llm = Llama()
        self.query = nn.Linear(D, POINT_W, bias=False)
        self.key = nn.Linear(D, POINT_W, bias=False)
        directions, _ = torch.linalg.qr(torch.randn(D, ACTION_DIM))
        self.register_buffer("directions", directions.T.contiguous())  # (8, 256) orthonormal rows

    def loss(self, x):
        feats = self.proj2(F.gelu(self.proj1(self.tower(x["images"]))))       # (b, 256, D)
        tok = self.llm.embed(x["ids"])                                          # (b, prompt + answer, D)
        seq = torch.cat([tok[:, :IMAGE_AT], feats, tok[:, IMAGE_AT + 1:]], 1)  # (b, POSITIONS, D)
        flat = seq.reshape(B * POSITIONS, D)
        fed = feats.reshape(B * TOKENS, D)[x["fed_rows"]]
        flat = flat.index_add(0, x["fed_at"], fed)
        states = self.llm(flat.view(B, POSITIONS, D)).reshape(B * POSITIONS, D)
        # Next-token loss, the smoothed rows' target a Gaussian over the number tokens.
        log_p = F.log_softmax(self.llm.lm_head(states[x["supervised_at"]]), 1)
        picked = log_p.gather(1, x["targets"].unsqueeze(1)).squeeze(1)
        plain = (picked * x["plain"]).sum()
        soft = (x["q"] * log_p[x["smoothed_rows"]][:, DIGITS]).sum()
        loss = -(plain + soft) / log_p.shape[0]
        # The fed-value loss at each action's token.
        values = feats.reshape(B * TOKENS, D)[x["action_rows"]] @ self.directions.T
        loss = loss + FED_WEIGHT * (((values - x["values"]) ** 2) * x["value_mask"]).sum() / values.shape[0]
        # The pointing loss: the state before each point scores the image tokens' states.
        query = self.query(states[x["answer_at"]]).unsqueeze(1)                  # (n, 1, 64)
        image = states.view(B, POSITIONS, D)[:, IMAGE_AT:IMAGE_AT + TOKENS]
        keys = self.key(image.repeat_interleave(len(POINTS), 0))                 # (n, 256, 64), per point as llarva
        scores = (query @ keys.transpose(1, 2)).squeeze(1) / math.sqrt(POINT_W)
        pointing = -(x["point_q"] * F.log_softmax(scores, 1)).sum(1).mean()
        return loss + POINT_WEIGHT * pointing


def gaussian_grid(at):                      # llarva's gaussian_target over the token centres
    c = (torch.arange(SIDE, dtype=torch.float32) + 0.5) / SIDE
    d2 = (c.view(1, 1, SIDE) - at[:, 0].view(-1, 1, 1)) ** 2 + (c.view(1, SIDE, 1) - at[:, 1].view(-1, 1, 1)) ** 2
    w = torch.exp(-d2 / (2 * POINT_SIGMA ** 2)).reshape(-1, TOKENS)
    return w / w.sum(1, keepdim=True)


def batch():
    written = {first + k for first, n in POINTS for k in range(n)}
    supervised = [j for j in range(ANSWER) if j not in written]
    ids = torch.randint(5, VOCAB, (B, PROMPT + ANSWER))
    ids[:, 0], ids[:, IMAGE_AT] = 1, 4      # <s>, <image>
    point_tokens = torch.randint(0, TOKENS, (B, len(POINTS)))
    fed_at, fed_rows = [], []
    for i in range(B):
        for p, (first, _) in enumerate(POINTS):
            fed_at.append(i * POSITIONS + FIRST + first)
            fed_rows.append(i * TOKENS + point_tokens[i, p])
        for start, end, p in ACTIONS:
            for j in range(start, end):
                fed_at.append(i * POSITIONS + FIRST + j)
                fed_rows.append(i * TOKENS + point_tokens[i, p])
    answer = ids[:, PROMPT:]
    for j in SMOOTHED:
        answer[:, j] = DIGITS[torch.randint(0, 1000, (B,))]
    targets = answer[:, supervised].reshape(-1)
    rows = [i * len(supervised) + supervised.index(j) for i in range(B) for j in SMOOTHED]
    plain = torch.ones(B * len(supervised))
    plain[rows] = 0.0
    centre = torch.randint(0, 1000, (len(rows), 1)).float()
    q = torch.exp(-(torch.arange(1000).float().view(1, -1) - centre) ** 2 / (2 * SMOOTH_SIGMA ** 2))
    n_actions = B * len(ACTIONS)
    mask = torch.zeros(n_actions, ACTION_DIM)
    mask[:, :a.action_values] = 1.0
    return {
        "images": torch.randn(B, 3, IMAGE, IMAGE).clamp(-1, 1),
        "ids": ids,
        "fed_at": torch.tensor(fed_at), "fed_rows": torch.tensor(fed_rows),
        "supervised_at": torch.tensor([i * POSITIONS + FIRST + j - 1 for i in range(B) for j in supervised]),
        "targets": targets, "plain": plain, "smoothed_rows": torch.tensor(rows, dtype=torch.long),
        "q": q / q.sum(1, keepdim=True),
        "action_rows": torch.tensor([i * TOKENS + point_tokens[i, p] for i in range(B) for _, _, p in ACTIONS]),
        "values": torch.rand(n_actions, ACTION_DIM) * mask, "value_mask": mask,
        "answer_at": torch.tensor([i * POSITIONS + FIRST + first - 1 for i in range(B) for first, _ in POINTS]),
        "point_q": gaussian_grid(torch.rand(B * len(POINTS), 2)),
    }


x = batch()
model = PointingModel().train()
params = [q for q in model.parameters() if q.requires_grad]
n_params = sum(q.numel() for q in params)
opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)


def step():
    opt.zero_grad(set_to_none=True)
    loss = model.loss(x)
    loss.backward()
    torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(q.grad) for q in params]))
    opt.step()
    return loss.item()


print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, "
      f"batch {B}, {POSITIONS} positions ({PROMPT} prompt tokens, {TOKENS} image tokens, {ANSWER} answer tokens)")
print(f"parameters: {n_params} ({'matches' if n_params == 4125664 else 'differs from'} llarva's 4125664)")
for _ in range(a.warmup):
    step()
times, start = [], time.perf_counter()
while not times or time.perf_counter() - start < a.seconds:
    t = time.perf_counter()
    loss = step()
    times.append(time.perf_counter() - t)
window = time.perf_counter() - start
med = sorted(times)[len(times) // 2]
print(f"llarva-tiny-conv: {n_params} parameters, {len(times)} steps in {window:.1f} s, median {med * 1e3:.0f} ms/step "
      f"({B / med:.2f} samples/s), mean {window / len(times) * 1e3:.0f} ms ({len(times) * B / window:.2f} "
      f"samples/s), loss {loss:.3f}")
print(f"{B / med:.2f} llarva-tiny-conv training samples/s (batch {B}, {POSITIONS} positions)")
