"""The paper's comparison: methods, their envs, one run per (task, method), Table I.

A *method* is an agent plus whether the CBF filter sits between it and the
env: the paper's four (GMPC, MPPI, MPPI-CBF, GMPC-CBF) and the shipped RL
policies with and without the filter. Every method of a task is evaluated by
:func:`agents.harness.episodes.evaluate` on the same episode starts, in an env made
with ``terminate_on_collision=False`` so that unsafe episodes run to the end
and their cost is comparable (the paper's Table I reads the cost of safe
episodes).
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from agents.base import Agent
from agents.harness.episodes import EvaluationResult, Summary, evaluate

__all__ = [
    "DEFAULT_METHODS",
    "TASKS",
    "TUNED",
    "Method",
    "build",
    "method_names",
    "parse_method",
    "run_comparison",
    "table_markdown",
    "write_csv",
]

#: The compared tasks with the short names used in tables and file names.
TASKS: dict[str, str] = {"SafeNav/Unicycle-v0": "unicycle", "SafeNav/QuadrotorRoom-v0": "quadrotor"}


@dataclass(frozen=True)
class Method:
    """One row of the comparison.

    Attributes:
        name: Display name, e.g. ``"GMPC-CBF"`` or ``"SAC-CBF"``.
        agent: ``"gmpc"``, ``"mppi"`` or a shipped policy's algorithm (``"sac"``, ``"ppo"``).
        filtered: Whether the CBF filter corrects the agent's actions.
        shielded: For policies: the one trained with the filter in the loop.
    """

    name: str
    agent: str
    filtered: bool
    shielded: bool = False

    @property
    def slug(self) -> str:
        """A file-name-safe version of ``name``."""
        return self.name.lower().replace("(", "").replace(")", "").replace(" ", "-")


def parse_method(name: str) -> Method:
    """Parse ``AGENT[-shielded][-CBF]`` (case-insensitive), e.g. ``"sac-shielded-cbf"``."""
    parts = name.strip().lower().split("-")
    filtered = parts[-1] == "cbf"
    parts = parts[:-1] if filtered else parts
    shielded = len(parts) > 1 and parts[-1] == "shielded"
    parts = parts[:-1] if shielded else parts
    if len(parts) != 1 or parts[0] not in _AGENTS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(method_names())}")
    agent = parts[0]
    if shielded and agent in _PLANNERS:
        raise ValueError(f"method {name!r}: only RL policies come in a shielded-trained variant")
    display = agent.upper() + ("-shielded" if shielded else "") + ("-CBF" if filtered else "")
    return Method(display, agent, filtered, shielded)


_PLANNERS = ("gmpc", "mppi")
_POLICIES = ("sac", "ppo")
_AGENTS = _PLANNERS + _POLICIES


def method_names() -> list[str]:
    """Every method name :func:`parse_method` accepts."""
    names = [p + s for p in ("GMPC", "MPPI") for s in ("", "-CBF")]
    names += [p.upper() + s for p in _POLICIES for s in ("", "-CBF", "-shielded", "-shielded-CBF")]
    return names


#: The default ``safe-nav compare`` rows: the paper's four, then the RL policies.
DEFAULT_METHODS: tuple[str, ...] = (
    "GMPC",
    "MPPI",
    "MPPI-CBF",
    "GMPC-CBF",
    "SAC",
    "SAC-CBF",
    "SAC-shielded-CBF",
    "PPO",
    "PPO-CBF",
    "PPO-shielded-CBF",
)


#: Planner settings a method uses instead of its config defaults, per ``(env id,
#: method name)``. Each planner row had its own penalty sweep (``safe-nav sweep
#: --method M --param penalty_weight``, 100 episodes, lowest cost over safe
#: episodes at no loss of safety); an entry exists only where the best value beats
#: the config default by more than 0.5 % on seed 0 and keeps that order on seed 1.
#: The other rows' best values are within 0.5 % of their defaults, which they keep.
#:
#: - Unicycle GMPC-CBF, ``lambda`` 0 / 0.5 / 1 / 2 / 5 / 10 (default) / 20 ->
#:   0.905 / 0.901 / 0.905 / 0.913 / 0.917 / 0.920 / 0.917, all 100 % safe (seed 1:
#:   0.5 -> 0.915, 10 -> 0.927; 500 starts: 0.912 vs 0.926, 100 % safe). Under the
#:   filter a weak penalty is cheaper: the filter corrects only the steps that need
#:   it, a strong penalty keeps the whole plan ``delta`` away. Unfiltered GMPC at
#:   ``lambda = 0.5`` is safe on none of the 100 starts (its own best is 10).
TUNED: dict[tuple[str, str], dict[str, Any]] = {
    ("SafeNav/Unicycle-v0", "GMPC-CBF"): {"penalty_weight": 0.5},
}


def build(
    method: Method,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    agent_overrides: Mapping[str, Any] | None = None,
    compile: bool = False,
) -> tuple[Agent, gym.Env]:
    """Make the env (filtered if the method says so) and the agent for ``method``.

    Args:
        method: The method.
        env_id: A registered SafeNav id.
        env_kwargs: Extra ``gym.make`` arguments (e.g. ``barrier_alpha``).
        agent_overrides: Planner config fields to replace (e.g. ``penalty_weight``),
            on top of the method's :data:`TUNED` settings.
        compile: Planners: ``torch.compile`` the solver (fast steps after a one-off
            compile, cached on disk by torch); ignored for policies.

    Returns:
        ``(agent, env)``.
    """
    import safe_nav_envs  # noqa: F401 - registers the ids
    from wrappers import CBFSafetyFilter

    if env_id not in TASKS:
        raise ValueError(f"unknown env {env_id!r}; known: {', '.join(TASKS)}")
    env: gym.Env = gym.make(env_id, terminate_on_collision=False, **dict(env_kwargs or {}))
    if method.filtered:
        env = CBFSafetyFilter(env)
    overrides = {**TUNED.get((env_id, method.name), {}), **dict(agent_overrides or {})}
    if compile and method.agent in _PLANNERS:
        overrides.setdefault("compile", True)
    agent: Agent
    if method.agent in _PLANNERS:
        if method.agent == "gmpc":
            from agents.gmpc import GMPC, GMPCConfig

            agent = GMPC.from_env(env, _config(GMPCConfig, overrides))
        else:
            from agents.mppi import MPPI, MPPIConfig

            agent = MPPI.from_env(env, _config(MPPIConfig, overrides))
    else:
        if overrides:
            raise ValueError(f"method {method.name}: policies take no planner overrides, got {sorted(overrides)}")
        from agents.policy import load_policy

        agent = load_policy(method.agent, env_id, shielded=method.shielded, env=env)
    return agent, env


def _config(cls: Callable[..., Any], overrides: dict[str, Any]) -> Any:
    base = cls()
    unknown = set(overrides) - {f.name for f in dataclasses.fields(base)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {sorted(unknown)}")
    return dataclasses.replace(base, **{k: _like(getattr(base, k), v) for k, v in overrides.items()})


def _like(default: Any, value: Any) -> Any:
    # Sweep values arrive as floats; an integral one may set a count (max_iterations=8).
    is_count = isinstance(default, int) and not isinstance(default, bool)
    if is_count and isinstance(value, float) and value.is_integer():
        return int(value)
    return value


def run_comparison(
    env_ids: Sequence[str],
    methods: Sequence[Method],
    n_episodes: int,
    seed: int,
    out_dir: Path,
    progress: Callable[[str], Callable[[Iterable[int]], Iterable[int]]] | None = None,
    record_trajectory: bool = False,
    compile: bool = False,
) -> dict[str, dict[str, EvaluationResult]]:
    """Evaluate every method on every task, streaming records to ``out_dir/TASK/METHOD.jsonl``.

    A rerun with the same ``out_dir`` resumes: finished episodes are read back,
    not run again. ``compile`` is passed to :func:`build`.

    Returns:
        ``results[env_id][method.name]``.
    """
    results: dict[str, dict[str, EvaluationResult]] = {}
    for env_id in env_ids:
        results[env_id] = {}
        for method in methods:
            agent, env = build(method, env_id, compile=compile)
            path = out_dir / TASKS[env_id] / f"{method.slug}.jsonl"
            label = f"{TASKS[env_id]} {method.name}"
            results[env_id][method.name] = evaluate(
                agent,
                env,
                n_episodes,
                seed,
                jsonl_path=path,
                record_trajectory=record_trajectory,
                progress=False if progress is None else progress(label),
            )
            env.close()
    return results


def _fmt(value: float, digits: int) -> str:
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def step_time(summary: Summary) -> float:
    """Median agent time plus median filter time per step, in s (the table's time column)."""
    filt = 0.0 if math.isnan(summary.filter_time_median) else summary.filter_time_median
    return summary.step_time_median + filt


def table_markdown(summaries: Mapping[str, Mapping[str, Summary]]) -> str:
    """Table I's layout: one row per method, cost / safety % / time per step for each task side by side.

    ``cost`` is the mean over safe episodes (the paper's reading), ``time`` the
    median agent plus filter time per step.
    """
    env_ids = list(summaries)
    methods: list[str] = []
    for env_id in env_ids:
        methods += [m for m in summaries[env_id] if m not in methods]
    head = "| method | " + " | ".join(f"{TASKS[e]} cost | safe % | goal % | time/step ms" for e in env_ids) + " |"
    rule = "|---|" + "---|---|---|---|" * len(env_ids)
    rows = [head, rule]
    for m in methods:
        cells = []
        for e in env_ids:
            s = summaries[e].get(m)
            if s is None:
                cells += ["", "", "", ""]
            else:
                cells += [
                    _fmt(s.cost_safe, 3),
                    _fmt(s.safety_rate, 0),
                    _fmt(s.goal_rate, 0),
                    _fmt(1e3 * step_time(s), 2),
                ]
        rows.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def write_csv(path: Path, summaries: Mapping[str, Mapping[str, Summary]]) -> None:
    """One row per (task, method) with every :class:`Summary` field."""
    fields = [f.name for f in dataclasses.fields(Summary)]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", "method", *fields, "step_time"])
        for env_id, by_method in summaries.items():
            for name, s in by_method.items():
                writer.writerow([TASKS[env_id], name, *(getattr(s, f) for f in fields), step_time(s)])
