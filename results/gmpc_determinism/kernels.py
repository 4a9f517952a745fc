import sys

import numpy as np
import torch

import safe_nav_envs  # noqa
from agents.harness.comparison import build
from agents.harness.methods import parse_method

torch.manual_seed(0)
x = torch.randn(1000, dtype=torch.float64)
out = {
    "tanh": torch.tanh(x),
    "sin": torch.sin(x),
    "cos": torch.cos(x),
    "exp": torch.exp(x),
    "sum80": torch.randn(1000, 80, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).sum(-1),
    "norm": torch.linalg.vector_norm(
        torch.randn(1000, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2)), dim=-1
    ),
}
agent, env = build(parse_method("GMPC"), "quadrotor")
obs, info = env.reset(seed=0)
xs = torch.as_tensor(info["state"]).unsqueeze(0)
z = 0.5 * torch.randn(1, 8, 40, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
with torch.no_grad():
    f, g = agent._value_and_grad(z, xs.unsqueeze(1))
out["fg_f"], out["fg_g"] = f.flatten(), g.flatten()
np.savez(sys.argv[1], **{k: v.numpy() for k, v in out.items()})
