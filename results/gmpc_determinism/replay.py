"""Probe: eager vs compiled GMPC on the comparison's quadrotor episode, step by step (issue 26 determinism)."""

from __future__ import annotations

import json
import sys

import torch

import safe_nav_envs  # noqa: F401
from agents.harness.comparison import build
from agents.harness.methods import parse_method
from agents.harness.records import episode_seed
from agents.lbfgs import _direction
from agents.planning import num_threads, shift_plan

task_name = sys.argv[1] if len(sys.argv) > 1 else "quadrotor"
episode = int(sys.argv[2]) if len(sys.argv) > 2 else 0
steps_max = int(sys.argv[3]) if len(sys.argv) > 3 else 60
method = parse_method("GMPC")
eager, env = build(method, task_name, compile=False)
comp, _ = build(method, task_name, compile=True)
cfg = eager.config
print("config", cfg, flush=True)
seed = episode_seed(0, episode)
eager.reset(seed)
comp.reset(seed)
obs, info = env.reset(seed=seed)
first = None
log = []
for k in range(steps_max):
    x = torch.as_tensor(info["state"], dtype=cfg.dtype).unsqueeze(0)
    z_prev_e = None if eager._z_prev is None else eager._z_prev.clone()
    z_prev_c = None if comp._z_prev is None else comp._z_prev.clone()
    ue = eager.plan(x)
    uc = comp.plan(x)
    dz = float((eager._z_prev - comp._z_prev).abs().max())
    du = float((ue - uc).abs().max())
    row = {
        "step": k,
        "dz": dz,
        "du": du,
        "iters_e": eager.stats.last_iterations,
        "iters_c": comp.stats.last_iterations,
        "evals_e": eager.stats.last_evaluations,
        "evals_c": comp.stats.last_evaluations,
        "cost_e": float(eager.last_cost[0]),
        "cost_c": float(comp.last_cost[0]),
    }
    log.append(row)
    print(row, flush=True)
    if dz != 0 and first is None:
        first = (k, x, z_prev_e, z_prev_c)
    obs, r, term, trunc, info = env.step(ue[0].numpy())
    if term or trunc:
        break
if first is None:
    print("no difference in", len(log), "steps")
    sys.exit(0)
k, x, zpe, zpc = first
print(f"first differing step {k}; warm starts equal: {zpe is None or bool(torch.equal(zpe, zpc))}")
# Replay that solve iteration by iteration from the same z0 (eager's warm start).

H, nu = cfg.horizon, eager.task.nu
z0 = (
    x.new_zeros(1, H * nu)
    if zpe is None
    else shift_plan(zpe.view(1, H, nu)).reshape(1, -1).clamp(-cfg.warm_start_clamp, cfg.warm_start_clamp)
)
steps = eager._steps
with torch.no_grad(), num_threads(cfg.num_threads):
    se = eager._start_chunk(z0, x, steps, iterations=eager._first_chunk)
    sc = comp._start(z0, x, steps)
    for it in range(1, cfg.max_iterations + 1):
        diff = {
            f: float((getattr(se, f).double() - getattr(sc, f).double()).abs().max()) for f in ("z", "f", "g", "gamma")
        }
        print(
            f"after iteration {it}: done e/c {bool(se.done[0])}/{bool(sc.done[0])}"
            f" iters {int(se.iterations[0])}/{int(sc.iterations[0])} |dz| {diff['z']:.3e} |df| {diff['f']:.3e}"
            f" |dg| {diff['g']:.3e} f_e {float(se.f[0])!r} f_c {float(sc.f[0])!r}"
        )
        if bool(se.done.all()) and bool(sc.done.all()):
            break
        # The tests of the next iteration, evaluated eagerly from each state: their margins.
        for name, s in (("eager", se), ("compiled", sc)):
            if bool(s.done[0]):
                continue
            d, gd = _direction(s)
            trials = s.z.unsqueeze(1) + steps.view(1, -1, 1) * d.unsqueeze(1)
            ft, gt = eager._value_and_grad(trials, x.unsqueeze(1))
            rhs = s.f.unsqueeze(-1) + cfg.armijo_c1 * steps * gd.unsqueeze(-1)
            armijo = ft <= rhs
            score = torch.where(armijo, ft, torch.full_like(ft, float("inf")))
            order = score[0].sort().values
            b = int(score[0].argmin())
            fnew = ft[0, b]
            change = float((s.f[0] - fnew).abs())
            thresh = cfg.tol_change * (1 + float(s.f[0].abs()))
            print(
                f"   [{name}] next: armijo {armijo[0].int().tolist()}"
                f" margins(rhs-ft) {[f'{v:.2e}' for v in (rhs - ft)[0].tolist()]}"
                f" best {b} gap2nd {float(order[1] - order[0]) if torch.isfinite(order[1]) else float('inf'):.3e}"
                f" change {change:.6e} vs tol {thresh:.6e} (ratio {change / thresh:.9f})"
                f" gmax {float(gt[0, b].abs().max()):.3e}"
            )
        se = eager._iteration(se, x, steps)
        sc = comp._chunk(sc, x, steps)
with open(f"replay_{task_name}_{episode}.json", "w") as f:
    json.dump(log, f)
