"""A cleanrl-style PPO (continuous actions, Gaussian policy, GAE, clipped surrogate) in numpy
only, for the smoke test: it exercises the vector env the way a training loop does (batched
steps, next-step autoreset, truncation bootstrapping). It makes no claim about learning."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium.spaces import flatten, flatten_space


class Adam:
    def __init__(self, params: list[np.ndarray], lr: float) -> None:
        self.params, self.lr, self.t = params, lr, 0
        self.m = [np.zeros_like(p) for p in params]
        self.v = [np.zeros_like(p) for p in params]

    def step(self, grads: list[np.ndarray]) -> None:
        self.t += 1
        b1, b2, eps = 0.9, 0.999, 1e-5
        for p, g, m, v in zip(self.params, grads, self.m, self.v):
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            p -= self.lr * (m / (1 - b1**self.t)) / (np.sqrt(v / (1 - b2**self.t)) + eps)


class Mlp:
    """x → tanh → tanh → linear, with hand-written backprop."""

    def __init__(self, rng: np.random.Generator, sizes: list[int], out_scale: float) -> None:
        self.params: list[np.ndarray] = []
        for k, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            scale = out_scale if k == len(sizes) - 2 else np.sqrt(2.0)
            w = rng.normal(0.0, 1.0, (a, b)) * scale / np.sqrt(a)
            self.params += [w, np.zeros(b)]

    def forward(self, x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        acts = [x]
        h = x
        n = len(self.params) // 2
        for k in range(n):
            h = h @ self.params[2 * k] + self.params[2 * k + 1]
            if k < n - 1:
                h = np.tanh(h)
            acts.append(h)
        return h, acts

    def backward(self, acts: list[np.ndarray], grad_out: np.ndarray) -> list[np.ndarray]:
        n = len(self.params) // 2
        grads: list[np.ndarray] = [np.empty(0)] * len(self.params)
        g = grad_out
        for k in reversed(range(n)):
            grads[2 * k] = acts[k].T @ g
            grads[2 * k + 1] = g.sum(axis=0)
            if k > 0:
                g = (g @ self.params[2 * k].T) * (1.0 - acts[k] ** 2)
        return grads


@dataclass
class PpoStats:
    env_steps: int
    updates: int
    episodes: int
    policy_loss: float
    value_loss: float
    parameter_change: float


def train(envs, total_steps: int = 4096, rollout: int = 64, epochs: int = 4, minibatches: int = 4, seed: int = 0) -> PpoStats:
    """Runs PPO on a gymnasium VectorEnv (next-step autoreset) for `total_steps` env steps."""
    gamma, lam, clip, vf_coef, ent_coef, lr = 0.99, 0.95, 0.2, 0.5, 0.0, 3e-4
    rng = np.random.default_rng(seed)
    n = envs.num_envs
    space = envs.single_observation_space
    dim = flatten_space(space).shape[0]
    pi = Mlp(rng, [dim, 64, 64, 2], 0.01)
    vf = Mlp(rng, [dim, 64, 64, 1], 1.0)
    log_std = np.full(2, -0.5)
    params = pi.params + vf.params + [log_std]
    start = [p.copy() for p in params]
    opt = Adam(params, lr)

    def features(obs: dict) -> np.ndarray:
        # Positions are tens of metres: scale to order one.
        return np.stack([flatten(space, {k: v[i] for k, v in obs.items()}) for i in range(n)]).astype(np.float64) / 30.0

    obs, _ = envs.reset(seed=seed)
    x = features(obs)
    prev_done = np.zeros(n, dtype=bool)
    steps = updates = episodes = 0
    pl = vl = 0.0
    while steps < total_steps:
        xs, acts, logps, rews, vals, terms, truncs, valid = [], [], [], [], [], [], [], []
        for _ in range(rollout):
            mu, _ = pi.forward(x)
            v, _ = vf.forward(x)
            std = np.exp(log_std)
            a = mu + std * rng.normal(size=mu.shape)
            logp = -0.5 * (((a - mu) / std) ** 2).sum(1) - log_std.sum() - np.log(2 * np.pi)
            obs, r, te, tr, _ = envs.step(np.clip(a, -1.0, 1.0).astype(np.float32))
            xs.append(x)
            acts.append(a)
            logps.append(logp)
            rews.append(r)
            vals.append(v[:, 0])
            terms.append(te)
            truncs.append(tr)
            # Next-step autoreset: a step right after an episode's end is the reset, not a transition.
            valid.append(~prev_done)
            episodes += int((te | tr).sum())
            prev_done = te | tr
            x = features(obs)
            steps += n
        v_last = vf.forward(x)[0][:, 0]
        T = len(rews)
        adv = np.zeros((T, n))
        last = np.zeros(n)
        for t in reversed(range(T)):
            v_next = v_last if t == T - 1 else vals[t + 1]
            # After a terminal step the next input is the terminal observation itself (next-step
            # autoreset): bootstrap a time-out from it, never a termination.
            nonterminal = 1.0 - terms[t]
            done = terms[t] | truncs[t]
            delta = rews[t] + gamma * v_next * nonterminal - vals[t]
            last = delta + gamma * lam * nonterminal * (~done) * last
            last = np.where(valid[t], last, 0.0)
            adv[t] = last
        ret = adv + np.array(vals)
        mask = np.array(valid).reshape(-1)
        bx = np.concatenate(xs)[mask]
        ba = np.concatenate(acts)[mask]
        blogp = np.concatenate(logps)[mask]
        badv = adv.reshape(-1)[mask]
        bret = ret.reshape(-1)[mask]
        size = bx.shape[0]
        for _ in range(epochs):
            order = rng.permutation(size)
            for mb in np.array_split(order, minibatches):
                if mb.size == 0:
                    continue
                xb, ab, lb, advb, rb = bx[mb], ba[mb], blogp[mb], badv[mb], bret[mb]
                advb = (advb - advb.mean()) / (advb.std() + 1e-8)
                mu, pacts = pi.forward(xb)
                v, vacts = vf.forward(xb)
                std = np.exp(log_std)
                z = (ab - mu) / std
                logp = -0.5 * (z**2).sum(1) - log_std.sum() - np.log(2 * np.pi)
                ratio = np.exp(logp - lb)
                unclipped = ratio * advb
                clipped = np.clip(ratio, 1 - clip, 1 + clip) * advb
                m = mb.size
                pl = float(-np.minimum(unclipped, clipped).mean())
                vl = float(0.5 * ((v[:, 0] - rb) ** 2).mean())
                d_ratio = np.where(unclipped <= clipped, -advb, 0.0) / m
                d_logp = d_ratio * ratio
                g_mu = (d_logp[:, None] * z / std)
                g_log_std = (d_logp[:, None] * (z**2 - 1.0)).sum(0) - ent_coef
                g_v = vf_coef * (v - rb[:, None]) / m
                grads = pi.backward(pacts, g_mu) + vf.backward(vacts, g_v) + [g_log_std]
                norm = np.sqrt(sum(float((g**2).sum()) for g in grads))
                if norm > 0.5:
                    grads = [g * (0.5 / norm) for g in grads]
                opt.step(grads)
        updates += 1
        for p in params:
            if not np.all(np.isfinite(p)):
                raise FloatingPointError("non-finite parameters")
    change = float(sum(np.abs(p - s).sum() for p, s in zip(params, start)))
    return PpoStats(steps, updates, episodes, pl, vl, change)
