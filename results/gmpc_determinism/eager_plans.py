"""Eager GMPC on quadrotor episode 0: the per-step plans, saved, to compare across ATEN_CPU_CAPABILITY values."""

import sys

import numpy as np
import torch

import safe_nav_envs  # noqa: F401
from agents.harness.comparison import build
from agents.harness.methods import parse_method
from agents.harness.records import episode_seed

task = sys.argv[1]
out = sys.argv[2]
steps = int(sys.argv[3])
agent, env = build(parse_method("GMPC"), task)
seed = episode_seed(0, 0)
agent.reset(seed)
obs, info = env.reset(seed=seed)
zs, us, its = [], [], []
for _ in range(steps):
    u = agent.act(obs, info)
    zs.append(agent._z_prev.numpy().copy())
    us.append(u)
    its.append(agent.stats.last_iterations[0])
    obs, r, term, trunc, info = env.step(u)
    if term or trunc:
        break
np.savez(out, z=np.array(zs), u=np.array(us), it=np.array(its), cap=torch.backends.cpu.get_cpu_capability())
print(torch.backends.cpu.get_cpu_capability(), len(zs))
