"""An independent PyTorch IQL on an mcp dataset: the yardstick for `mcp train --algorithm oracle`.

Written here (not copied) after the standard design that CORL's `algorithms/offline/iql.py`
documents: twin Q, V and a Gaussian actor N(tanh(mu(s)), sigma^2) with a state-independent
log-std, all 2x256 ReLU; Adam 3e-4; batch 256; gamma 0.99; target tau 0.005; beta 3;
expectile 0.7; advantage weights capped at 100; the actor's learning rate annealed on a
cosine over the run; states z-normalised (std floor 1e-3); rewards min-max normalised to
[0, 1]. Each step: V to the expectile of min target Q; Q to r + gamma (1 - d) V(s') with V(s')
read before V's update; the actor by AWR on the log-likelihood of the dataset action; target
Q soft-updated. Evaluation plays the mean action tanh(mu(s)) in Meta-World with the same
reset seeds as `mcp eval` (episode i: seed*1_000_003 + i), success at any step.

It needs torch, which the project's venv does not carry; use a venv of its own with the
project's requirements too:

    python3 -m venv /tmp/ref && /tmp/ref/bin/pip install torch==2.15.0 \
        -r crates/sim-bridge/python/requirements.txt
    PYTHONPATH=crates/sim-bridge/python /tmp/ref/bin/python tools/iql_reference.py \
        --data D.npz --task lever-pull --steps 10000 --eval-every 2500 --seed 0 --out R.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from torch import nn


def mlp(sizes, out_act=None):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, d, a):
        super().__init__()
        self.mean = mlp([d, 256, 256, a], nn.Tanh())
        self.log_std = nn.Parameter(torch.zeros(a))

    def log_prob(self, s, act):
        mu = self.mean(s)
        std = self.log_std.clamp(-5.0, 2.0).exp()
        return torch.distributions.Normal(mu, std).log_prob(act).sum(-1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--eval-every", type=int, default=2500)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)

    z = np.load(args.data)
    obs, act, nxt = z["observations"], z["actions"], z["next_observations"]
    rew, term = z["rewards"].astype(np.float32), z["terminals"].astype(np.float32)
    mean, std = obs.mean(0), np.maximum(obs.std(0), 1e-3)
    norm = lambda x: (x - mean) / std  # noqa: E731
    rew = (rew - rew.min()) / (rew.max() - rew.min())
    S, A, S2 = (torch.tensor(norm(obs), dtype=torch.float32), torch.tensor(act),
                torch.tensor(norm(nxt), dtype=torch.float32))
    R, D = torch.tensor(rew), torch.tensor(term)
    n, d, a = S.shape[0], S.shape[1], A.shape[1]

    q1, q2, v, pi = mlp([d + a, 256, 256, 1]), mlp([d + a, 256, 256, 1]), mlp([d, 256, 256, 1]), Actor(d, a)
    q1t, q2t = mlp([d + a, 256, 256, 1]), mlp([d + a, 256, 256, 1])
    q1t.load_state_dict(q1.state_dict())
    q2t.load_state_dict(q2.state_dict())
    q_opt = torch.optim.Adam(list(q1.parameters()) + list(q2.parameters()), lr=3e-4)
    v_opt = torch.optim.Adam(v.parameters(), lr=3e-4)
    pi_opt = torch.optim.Adam(pi.parameters(), lr=3e-4)
    pi_sched = torch.optim.lr_scheduler.CosineAnnealingLR(pi_opt, args.steps)

    from mcp_sim import envs

    _, _, env = envs.make(args.task)

    def evaluate(step):
        succ = []
        with torch.no_grad():
            for i in range(args.episodes):
                o = env.reset(args.seed * 1_000_003 + i)
                ok = False
                for _ in range(env.horizon):
                    x = torch.tensor(norm(o), dtype=torch.float32)[None]
                    o, _, te, tr, s = env.step(pi.mean(x)[0].numpy().astype(np.float32))
                    ok |= s
                    if ok or te or tr:
                        break
                succ.append(ok)
        rate = float(np.mean(succ))
        print(f"step {step:>6}: deterministic success {100 * rate:5.1f} %", flush=True)
        return rate

    curve = []
    t0 = time.time()
    for step in range(1, args.steps + 1):
        idx = torch.tensor(rng.integers(0, n, 256))
        s, ac, s2, r, dn = S[idx], A[idx], S2[idx], R[idx], D[idx]
        sa = torch.cat([s, ac], 1)
        with torch.no_grad():
            q_t = torch.min(q1t(sa), q2t(sa)).squeeze(-1)
            next_v = v(s2).squeeze(-1)
        # V: expectile of min target Q.
        u = q_t - v(s).squeeze(-1)
        v_loss = (torch.abs(0.7 - (u < 0).float()) * u**2).mean()
        v_opt.zero_grad()
        v_loss.backward()
        v_opt.step()
        adv = u.detach()
        # Q: TD to r + gamma (1 - d) V(s').
        y = r + 0.99 * (1.0 - dn) * next_v
        q_loss = 0.5 * (((q1(sa).squeeze(-1) - y) ** 2).mean() + ((q2(sa).squeeze(-1) - y) ** 2).mean())
        q_opt.zero_grad()
        q_loss.backward()
        q_opt.step()
        # Actor: AWR on the dataset action's log-likelihood.
        w = torch.exp(3.0 * adv).clamp(max=100.0)
        pi_loss = -(w * pi.log_prob(s, ac)).mean()
        pi_opt.zero_grad()
        pi_loss.backward()
        pi_opt.step()
        pi_sched.step()
        with torch.no_grad():
            for t, o in ((q1t, q1), (q2t, q2)):
                for pt, po in zip(t.parameters(), o.parameters()):
                    pt.mul_(0.995).add_(0.005 * po)
        if step % args.eval_every == 0:
            curve.append((step, evaluate(step)))
    wall = time.time() - t0
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"curve": curve, "steps": args.steps, "seed": args.seed, "wall_s": wall,
                       "data": args.data, "episodes": args.episodes,
                       "command": "python tools/iql_reference.py " + " ".join(sys.argv[1:]),
                       "date": time.strftime("%Y-%m-%d", time.gmtime())}, f, indent=1)


if __name__ == "__main__":
    main()
