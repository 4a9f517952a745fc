"""Eager only: the quadrotor's step-1 solve from its warm start and from that start + 1e-12 noise, per iteration."""

import torch

import safe_nav_envs  # noqa: F401
from agents.harness.comparison import build
from agents.harness.methods import parse_method
from agents.harness.records import episode_seed
from agents.lbfgs import _direction
from agents.planning import num_threads, shift_plan

agent, env = build(parse_method("GMPC"), "quadrotor")
cfg = agent.config
seed = episode_seed(0, 0)
agent.reset(seed)
obs, info = env.reset(seed=seed)
for step in range(2):
    x = torch.as_tensor(info["state"]).unsqueeze(0)
    if step == 1:
        break
    u = agent.act(obs, info)
    obs, *_, info = env.step(u)
H, nu = cfg.horizon, agent.task.nu
z0 = shift_plan(agent._z_prev.view(1, H, nu)).reshape(1, -1).clamp(-cfg.warm_start_clamp, cfg.warm_start_clamp)
pert = z0 + 1e-12 * torch.randn(z0.shape, generator=torch.Generator().manual_seed(0), dtype=z0.dtype)
steps = agent._steps
with torch.no_grad(), num_threads(1):
    sa = agent._start_chunk(z0, x, steps, iterations=0)
    sb = agent._start_chunk(pert, x, steps, iterations=0)
    for it in range(1, 21):
        picks = []
        for s in (sa, sb):
            d, gd = _direction(s)
            trials = s.z.unsqueeze(1) + steps.view(1, -1, 1) * d.unsqueeze(1)
            ft, gt = agent._value_and_grad(trials, x.unsqueeze(1))
            armijo = ft <= s.f.unsqueeze(-1) + cfg.armijo_c1 * steps * gd.unsqueeze(-1)
            score = torch.where(armijo, ft, torch.full_like(ft, float("inf")))
            picks.append((int(score.argmin()), armijo[0].int().tolist()))
        sa = agent._iteration(sa, x, steps)
        sb = agent._iteration(sb, x, steps)
        print(
            f"iter {it:2d}: |dz| {float((sa.z - sb.z).abs().max()):.2e} picks {picks[0][0]}/{picks[1][0]}"
            f" armijo equal {picks[0][1] == picks[1][1]} done {bool(sa.done[0])}/{bool(sb.done[0])}"
        )
