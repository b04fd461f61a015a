#!/usr/bin/env python3
"""PyTorch reference for `alsac bench learner`: one SAC update of batch 256 at the paper's sizes.

The networks are those of `common::nets` (SPEC.md section 3): the MLP 512x256 heads; LSTM-SAC's
embedding 30 -> 256 and LSTM 256; AL-SAC's entity attention (5 tokens of 6 floats, embedding
MLP 6 -> 256 -> 256 plus a learned per-entity vector, Q/K/V 256, softmax over tokens scaled by
1/sqrt(256), residual, pool 1280 -> 256) and LSTM 256 over K = 4 masked steps. Separate
encoders for the actor and each critic, twin critics with Polyak targets, automatic
temperature, Adam at 5e-4: the update of `learner::sac`.

Two variants:
- `plain`, what a PyTorch user writes (Stable-Baselines3's order): the state and next-state
  windows encoded separately, targets under `no_grad`, and the actor loss through the whole
  critics (`q(s, pi(s))`, so autograd also runs back through the critics' encoders).
- `lean`, the work `learner::fused` does: the actor's features of the K + 1 states computed
  once for both windows, and the actor loss on the critics' detached encodings of s.

`--autocast bf16` runs every update under `torch.autocast("cpu", dtype=torch.bfloat16)`: the
matrix products in bf16 (oneDNN's AMX or AVX512-BF16 kernels where the CPU has them), weights
and Adam in fp32, the one line a PyTorch user adds (what `learner.precision = "bf16"` is
measured against).

Usage: python3 tools/pytorch_sac_update.py --encoder attn-lstm --threads 1 --seconds 10
Prints one JSON line: encoder, variant, threads, updates_per_sec (median of the update times).
"""

import argparse
import json
import math
import statistics
import time

import torch
from torch import nn

OBS, ACT, ENT, ENT_DIM = 30, 3, 5, 6


class Attention(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.embed_in = nn.Linear(ENT_DIM, d)
        self.entity = nn.Parameter(torch.randn(ENT, d) * 0.1)
        self.embed_out = nn.Linear(d, d)
        self.q, self.k, self.v = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)
        self.pool = nn.Linear(ENT * d, d)
        self.d = d

    def forward(self, s):  # [N, 30] -> [N, d]
        n = s.shape[0]
        h = torch.relu(self.embed_in(s.view(n, ENT, ENT_DIM)) + self.entity)
        e = torch.relu(self.embed_out(h))
        scores = self.q(e) @ self.k(e).transpose(1, 2) / math.sqrt(self.d)
        a = torch.softmax(scores, dim=-1) @ self.v(e) + e
        return self.pool(a.reshape(n, ENT * self.d))


class Encoder(nn.Module):
    def __init__(self, kind, d=256, hidden=256):
        super().__init__()
        self.kind = kind
        if kind == "mlp":
            self.out = OBS
            return
        self.per_state = Attention(d) if kind == "attn-lstm" else nn.Sequential(nn.Linear(OBS, d), nn.ReLU())
        self.cell = nn.LSTMCell(d, hidden)
        self.out = hidden

    def features(self, states):  # [B, T, 30] -> per-state features [B, T, d]
        b, t, _ = states.shape
        return self.per_state(states.reshape(b * t, OBS)).view(b, t, -1)

    def window(self, x, mask):  # features [B, K, d], mask [B, K] -> [B, hidden]
        b, k, _ = x.shape
        h = x.new_zeros(b, self.cell.hidden_size)
        c = x.new_zeros(b, self.cell.hidden_size)
        for t in range(k):
            h2, c2 = self.cell(x[:, t], (h, c))
            m = mask[:, t : t + 1]
            h, c = h2 * m + h * (1 - m), c2 * m + c * (1 - m)
        return h

    def forward(self, states, mask):
        if self.kind == "mlp":
            return states[:, -1]
        return self.window(self.features(states), mask)


def mlp(i, widths, relu_last):
    layers = []
    for j, w in enumerate(widths):
        layers.append(nn.Linear(i, w))
        if relu_last or j + 1 < len(widths):
            layers.append(nn.ReLU())
        i = w
    return nn.Sequential(*layers)


class Policy(nn.Module):
    def __init__(self, kind):
        super().__init__()
        self.encoder = Encoder(kind)
        self.trunk = mlp(self.encoder.out, [512, 256], True)
        self.mean, self.log_std = nn.Linear(256, ACT), nn.Linear(256, ACT)

    def head(self, enc, noise):
        z = self.trunk(enc)
        mean = self.mean(z)
        log_std = torch.tanh(self.log_std(z)) * 11.0 - 9.0  # [-20, 2], as common::nets
        u = mean + log_std.exp() * noise
        gauss = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = (gauss - 2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return torch.tanh(u), log_prob


class Q(nn.Module):
    def __init__(self, kind):
        super().__init__()
        self.encoder = Encoder(kind)
        self.head = mlp(self.encoder.out + ACT, [512, 256, 1], False)

    def q_encoded(self, enc, a):
        return self.head(torch.cat([enc, a], -1)).squeeze(-1)


class Sac:
    def __init__(self, kind, variant):
        self.kind, self.variant = kind, variant
        self.actor = Policy(kind)
        self.q = nn.ModuleList([Q(kind), Q(kind)])
        self.target = nn.ModuleList([Q(kind), Q(kind)])
        self.target.load_state_dict(self.q.state_dict())
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=5e-4)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=5e-4)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=5e-4)

    def update(self, states, mask, actions, rewards, terminals, k):
        s, m = states[:, :k], mask[:, :k]
        s2, m2 = states[:, 1:], mask[:, 1:]
        alpha = self.log_alpha.exp().detach()
        b = states.shape[0]
        if self.variant == "lean" and self.kind != "mlp":
            feats = self.actor.encoder.features(states)  # K + 1 states, both windows
            enc_pi = self.actor.encoder.window(feats[:, :k], m)
            with torch.no_grad():
                enc_pi2 = self.actor.encoder.window(feats[:, 1:], m2)
        else:
            enc_pi = self.actor.encoder(s, m)
            with torch.no_grad():
                enc_pi2 = self.actor.encoder(s2, m2)
        with torch.no_grad():
            a2, logp2 = self.actor.head(enc_pi2, torch.randn(b, ACT))
            qt = torch.min(*[t.q_encoded(t.encoder(s2, m2), a2) for t in self.target])
            y = rewards + 0.99 * (1 - terminals) * (qt - alpha * logp2)
        encs = [q.encoder(s, m) for q in self.q]
        loss_q = sum(0.5 * ((q.q_encoded(e, actions) - y) ** 2).mean() for q, e in zip(self.q, encs))
        self.opt_q.zero_grad(set_to_none=True)
        loss_q.backward()
        self.opt_q.step()

        a, logp = self.actor.head(enc_pi, torch.randn(b, ACT))
        if self.variant == "lean":
            qpi = torch.min(*[q.q_encoded(e.detach(), a) for q, e in zip(self.q, encs)])
        else:
            qpi = torch.min(*[q.q_encoded(q.encoder(s, m), a) for q in self.q])
        loss_pi = (alpha * logp - qpi).mean()
        self.opt_actor.zero_grad(set_to_none=True)
        loss_pi.backward()
        self.opt_actor.step()

        loss_alpha = -(self.log_alpha * (logp.detach() - 3.0)).mean()
        self.opt_alpha.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.opt_alpha.step()
        with torch.no_grad():
            for p, t in zip(self.q.parameters(), self.target.parameters()):
                t.mul_(0.995).add_(p, alpha=0.005)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--encoder", default="attn-lstm", choices=["mlp", "lstm", "attn-lstm"])
    ap.add_argument("--variant", default="plain", choices=["plain", "lean"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--autocast", default="none", choices=["none", "bf16"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    b, k = args.batch, args.k
    states = torch.rand(b, k + 1, OBS) * 2 - 1
    mask = torch.ones(b, k + 1)
    mask[: b // 8, 0] = 0  # some windows start at an episode's start
    actions = torch.rand(b, ACT) * 2 - 1
    rewards = torch.randn(b)
    terminals = (torch.rand(b) < 0.05).float()
    sac = Sac(args.encoder, args.variant)
    cast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.autocast == "bf16")
    with cast:
        for _ in range(2):
            sac.update(states, mask, actions, rewards, terminals, k)
    times = []
    start = time.perf_counter()
    while time.perf_counter() - start < args.seconds or len(times) < 3:
        t = time.perf_counter()
        with cast:
            sac.update(states, mask, actions, rewards, terminals, k)
        times.append(time.perf_counter() - t)
    print(json.dumps({
        "encoder": args.encoder,
        "variant": args.variant,
        "autocast": args.autocast,
        "threads": args.threads,
        "torch": torch.__version__,
        "updates": len(times),
        "updates_per_sec": 1.0 / statistics.median(times),
    }))


if __name__ == "__main__":
    main()
