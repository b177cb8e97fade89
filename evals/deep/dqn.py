"""A small, fast DQN for CPU (PyTorch, one thread).

The Q-network is a 2×64 ReLU MLP whose weights live in ONE flat ``nn.Parameter``: the optimizer,
gradient clipping, the L2 term and the Polyak update then each touch a single tensor (on this
machine a per-op dispatch costs ~10 µs, which dominates a 64-sample step), and acting and the
target's forward pass run in numpy on zero-copy views of the flat weights (~20 µs instead of
~150 µs for a torch forward of one observation).

The trainer is plain DQN: uniform replay, target network updated by Polyak averaging with rate
ν after every gradient step, Huber loss, Adam, gradient-norm clip 10, ε-greedy with a linear
decay, and an L2 penalty λ·‖θ‖² on the online weights (the regulariser the service's λ scales).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .envs import OBS_SCALE, make_env


@dataclass
class DQNConfig:
    n_steps: int = 40_000          # environment steps
    hidden: int = 64
    lr: float = 1e-3
    nu: float = 5e-3               # Polyak rate per gradient step
    lam: float = 1e-4              # L2 weight (the loss gets lam * ||theta||^2)
    gamma: float = 0.99
    batch: int = 64
    buffer: int = 20_000
    learning_starts: int = 1_000
    train_every: int = 2           # env steps per gradient step
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_frac: float = 0.2          # fraction of the run over which eps decays linearly
    grad_clip: float = 10.0
    double: bool = True            # Double DQN target: the online net picks a', the target rates it
    max_episode_steps: int = 500   # the gymnasium default of both tasks


class FlatMLP:
    """A ReLU MLP in a single flat parameter; ``numpy_forward`` reads a float32 numpy view."""

    def __init__(self, torch, n_in: int, hidden: int, n_out: int, gen):
        self.torch = torch
        shapes = [(hidden, n_in), (hidden,), (hidden, hidden), (hidden,), (n_out, hidden), (n_out,)]
        self.offsets = []
        k = 0
        for sh in shapes:
            m = int(np.prod(sh))
            self.offsets.append((k, k + m, sh))
            k += m
        flat = torch.empty(k)
        # PyTorch's default nn.Linear initialisation: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        for (a, b, sh), fan_in in zip(self.offsets, [n_in, n_in, hidden, hidden, hidden, hidden]):
            bound = 1.0 / math.sqrt(fan_in)
            flat[a:b] = (torch.rand(b - a, generator=gen) * 2 - 1) * bound
        self.flat = torch.nn.Parameter(flat)
        self.view = self.flat.detach().numpy()  # shares memory with the parameter

    def parameters(self):
        return [self.flat]

    def forward(self, x):
        F = self.torch.nn.functional
        p = [self.flat[a:b].view(sh) for a, b, sh in self.offsets]
        h = F.relu(F.linear(x, p[0], p[1]))
        h = F.relu(F.linear(h, p[2], p[3]))
        return F.linear(h, p[4], p[5])

    def numpy_forward(self, x: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
        v = self.view if v is None else v
        o = self.offsets
        w1 = v[o[0][0]:o[0][1]].reshape(o[0][2])
        b1 = v[o[1][0]:o[1][1]]
        w2 = v[o[2][0]:o[2][1]].reshape(o[2][2])
        b2 = v[o[3][0]:o[3][1]]
        w3 = v[o[4][0]:o[4][1]].reshape(o[4][2])
        b3 = v[o[5][0]:o[5][1]]
        h = np.maximum(x @ w1.T + b1, 0.0)
        h = np.maximum(h @ w2.T + b2, 0.0)
        return h @ w3.T + b3


class Agent:
    """Holds ``nu`` and ``lam`` as attributes: HTScheduler sets them (polyak= / regularizer=)."""

    def __init__(self, cfg: DQNConfig, n_obs: int, n_act: int, seed: int):
        import torch

        self.torch = torch
        gen = torch.Generator().manual_seed(seed)
        self.net = FlatMLP(torch, n_obs, cfg.hidden, n_act, gen)
        self.target = FlatMLP(torch, n_obs, cfg.hidden, n_act, gen)
        with torch.no_grad():
            self.target.flat.copy_(self.net.flat)
        self.opt = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, foreach=False)
        self.net.flat.grad = torch.zeros_like(self.net.flat)
        self.last_grad_norm = 0.0
        flat, grad = self.net.flat.detach(), self.net.flat.grad
        self._p = [flat[a:b].view(sh) for a, b, sh in self.net.offsets]
        self._g = [grad[a:b].view(sh) for a, b, sh in self.net.offsets]
        self._arange = torch.arange(max(cfg.batch, 1))
        self.nu = cfg.nu
        self.lam = cfg.lam
        self.cfg = cfg
        self.n_act = n_act

    def q_numpy(self, obs: np.ndarray) -> np.ndarray:
        return self.net.numpy_forward(obs.astype(np.float32, copy=False))

    def train_step(self, s, a, r, s2, done) -> tuple[float, float]:
        """One gradient step on a sampled batch; returns (|TD| mean, max |target|).

        The Huber-loss gradient of the 2-hidden-layer MLP is written out with torch ops
        (no autograd graph: ~0.5 ms instead of ~1.6 ms per step here); ``autograd_step`` is the
        same step through autograd, and the test checks the two agree.
        """
        torch = self.torch
        cfg = self.cfg
        y = self._targets(r, s2, done)
        x = torch.from_numpy(s)
        at = torch.from_numpy(a)
        yt = torch.from_numpy(y)
        n = len(y)
        w1, b1, w2, b2, w3, b3 = self._p
        g_w1, g_b1, g_w2, g_b2, g_w3, g_b3 = self._g
        with torch.no_grad():
            h1 = torch.addmm(b1, x, w1.t()).clamp_(min=0.0)
            h2 = torch.addmm(b2, h1, w2.t()).clamp_(min=0.0)
            q = torch.addmm(b3, h2, w3.t())
            ar = self._arange[:n]
            diff = q[ar, at] - yt
            td = float(diff.abs().mean())
            dq = torch.zeros_like(q)
            dq[ar, at] = diff.clamp_(-1.0, 1.0).div_(n)   # d(smooth_l1 mean)/dq
            torch.mm(dq.t(), h2, out=g_w3)
            torch.sum(dq, 0, out=g_b3)
            dh2 = torch.mm(dq, w3).mul_(h2 > 0)
            torch.mm(dh2.t(), h1, out=g_w2)
            torch.sum(dh2, 0, out=g_b2)
            dh1 = torch.mm(dh2, w2).mul_(h1 > 0)
            torch.mm(dh1.t(), x, out=g_w1)
            torch.sum(dh1, 0, out=g_b1)
            self._finish_step()
        return td, float(np.max(np.abs(y)))

    def autograd_step(self, s, a, r, s2, done) -> tuple[float, float]:
        """The same step as ``train_step`` through autograd (for the test)."""
        torch = self.torch
        cfg = self.cfg
        y = self._targets(r, s2, done)
        q = self.net.forward(torch.from_numpy(s)).gather(1, torch.from_numpy(a).unsqueeze(1))
        loss = torch.nn.functional.smooth_l1_loss(q.squeeze(1), torch.from_numpy(y))
        grad, = torch.autograd.grad(loss, [self.net.flat])
        with torch.no_grad():
            self.net.flat.grad.copy_(grad)
            td = float((q.squeeze(1) - torch.from_numpy(y)).abs().mean())
            self._finish_step()
        return td, float(np.max(np.abs(y)))

    def _targets(self, r, s2, done) -> np.ndarray:
        cfg = self.cfg
        q_t = self.target.numpy_forward(s2)
        if cfg.double:
            a2 = self.net.numpy_forward(s2).argmax(axis=1)
            q_next = q_t[np.arange(len(a2)), a2]
        else:
            q_next = q_t.max(axis=1)
        return (r + cfg.gamma * (1.0 - done) * q_next).astype(np.float32)

    def _finish_step(self) -> None:
        """L2 term, gradient-norm clip, the optimizer step, then the Polyak target update."""
        flat, g = self.net.flat, self.net.flat.grad
        if self.lam:
            g.add_(flat.detach(), alpha=2.0 * self.lam)
        norm = float(g.norm())
        self.last_grad_norm = norm
        if norm > self.cfg.grad_clip:
            g.mul_(self.cfg.grad_clip / norm)
        self.opt.step()
        nu = self.nu
        if nu >= 1.0:
            self.target.flat.detach().copy_(flat.detach())
        else:
            self.target.flat.detach().lerp_(flat.detach(), nu)


class Replay:
    def __init__(self, cap: int, n_obs: int):
        self.s = np.zeros((cap, n_obs), np.float32)
        self.s2 = np.zeros((cap, n_obs), np.float32)
        self.a = np.zeros(cap, np.int64)
        self.r = np.zeros(cap, np.float32)
        self.d = np.zeros(cap, np.float32)
        self.cap, self.n, self.i = cap, 0, 0

    def add(self, s, a, r, s2, d):
        i = self.i
        self.s[i], self.a[i], self.r[i], self.s2[i], self.d[i] = s, a, r, s2, d
        self.i = (i + 1) % self.cap
        self.n = min(self.n + 1, self.cap)

    def sample(self, rng, k):
        idx = rng.integers(0, self.n, k)
        return self.s[idx], self.a[idx], self.r[idx], self.s2[idx], self.d[idx]


def train(task: str, cfg: DQNConfig, seed: int, drifting: bool = True,
          scheduler_factory=None, snapshot_states: int = 64, fixed_z: float | None = None) -> dict:
    """Train one DQN run. ``scheduler_factory(agent) -> HTScheduler | None`` wires the service.

    Returns the raw curves; ``run_episode_task`` in ``__init__`` turns them into the harness'
    record.
    """
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 1])
    env, z, speed = make_env(task, seed, cfg.n_steps, drifting, fixed_z, cfg.max_episode_steps)
    n_obs = env.observation_space.shape[0]
    n_act = env.action_space.n
    scale = OBS_SCALE[task].astype(np.float32)
    agent = Agent(cfg, n_obs, n_act, seed)
    sched = scheduler_factory(agent) if scheduler_factory is not None else None
    buf = Replay(cfg.buffer, n_obs)

    def snapshot(batch):
        st = batch["state"]
        if len(st) > snapshot_states:
            st = st[np.linspace(0, len(st) - 1, snapshot_states).astype(int)]
        q = agent.q_numpy((st * scale).astype(np.float32))  # back to the raw observation
        if not np.all(np.isfinite(q)) or np.max(np.abs(q)) > 1e6:
            return None
        return q

    t_start = time.perf_counter()
    c_start = time.process_time()
    obs, _ = env.reset(seed=seed)
    obs = np.asarray(obs, np.float32)
    ep_ret, ep_len = 0.0, 0
    curve, ep_end, ep_z = [], [], []
    diverged = False
    diverged_at = None
    losses = []
    max_q = 0.0
    eps_steps = max(1, int(cfg.eps_frac * cfg.n_steps))
    for t in range(1, cfg.n_steps + 1):
        eps = max(cfg.eps_end, cfg.eps_start - (cfg.eps_start - cfg.eps_end) * t / eps_steps)
        if diverged or rng.random() < eps:
            a = int(rng.integers(n_act))
        else:
            a = int(np.argmax(agent.q_numpy(obs)))
        nxt, r, term, trunc, _ = env.step(a)
        nxt = np.asarray(nxt, np.float32)
        buf.add(obs, a, r, nxt, float(term))
        if sched is not None and not diverged:
            sched.observe(state=obs / scale, a=a, r=float(r), phi_next=nxt / scale, t=t)
        ep_ret += r
        ep_len += 1
        if term or trunc:
            curve.append(ep_ret)
            ep_end.append(t)
            ep_z.append(float(z[t - 1]))
            ep_ret, ep_len = 0.0, 0
            obs, _ = env.reset()
            obs = np.asarray(obs, np.float32)
        else:
            obs = nxt
        if not diverged and t >= cfg.learning_starts and t % cfg.train_every == 0:
            loss, mq = agent.train_step(*buf.sample(rng, cfg.batch))
            max_q = max(max_q, mq)
            if t % 100 == 0:
                losses.append(loss)
            if not math.isfinite(loss) or not math.isfinite(mq) or mq > 1e6 \
                    or not math.isfinite(agent.last_grad_norm):
                diverged = True
                diverged_at = t
        if sched is not None and not diverged:
            sched.step(snapshot=snapshot)
    if sched is not None and not diverged:
        sched.flush(snapshot=snapshot)
    wall = time.perf_counter() - t_start
    cpu = time.process_time() - c_start
    env.close()
    return {
        "curve": curve,
        "episode_end_step": ep_end,
        "episode_z": ep_z,
        "z": z,
        "speed": speed,
        "diverged": diverged,
        "diverged_at": diverged_at,
        "losses": losses,
        "max_abs_target": max_q,
        "wall_s": wall,
        "cpu_s": cpu,
        "scheduler": sched,
    }
