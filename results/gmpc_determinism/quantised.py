"""Records of GMPC (eager or compiled, as built by the comparison) with and without the proposed quantisation.

python quantised.py TASK EPISODES MODE(eager|compiled) PATCH(0|1) OUT.json [GRID_EXPONENT (14)]
PATCH=1: after each plan the kept solution (the next warm start) is rounded to a 2^-GRID_EXPONENT grid
in the tanh variables and the applied input to float32 (the proposed change to GMPC.plan, as a wrapper
of the agent's plan here).
"""

import json
import sys

import torch

import safe_nav_envs  # noqa: F401
from agents.harness.comparison import build
from agents.harness.episodes import evaluate
from agents.harness.methods import parse_method

task, n, mode, patch, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1", sys.argv[5]
agent, env = build(parse_method("GMPC"), task, compile=(mode == "compiled"))
GRID = 2.0 ** -(int(sys.argv[6]) if len(sys.argv) > 6 else 14)
if patch:
    base_plan = agent.plan

    def plan(x):
        u = base_plan(x)
        agent._z_prev = torch.round(agent._z_prev / GRID) * GRID
        return u.float().double()

    agent.plan = plan
rec = evaluate(agent, env, n, seed=0, record_trajectory=True).records
with open(out, "w") as f:
    json.dump(
        {
            "cap": torch.backends.cpu.get_cpu_capability(),
            "costs": [r.cost for r in rec],
            "safe": [r.safe for r in rec],
            "traj": [r.trajectory for r in rec],
        },
        f,
    )
print(mode, patch, torch.backends.cpu.get_cpu_capability(), [round(r.cost, 6) for r in rec])
