"""The safety filter's stress suite run: every (task, stress controller, start set) behind the default filter.

The logic of ``scripts/stress_filter.py`` (its command line is :func:`main`); the cases and
their runs are :mod:`agents.harness.stress`.

Runs :mod:`agents.harness.stress` over every registered task, each of its stress
stress controllers (``task.stress_controllers()``: uniformly random, adversarial, and the
task's own, e.g. the quadrotor's attitude-holding ones) and each of its start sets
(``task.start_sets()``: the env's start distribution, states uniform in the set the
filter certifies, and the task's own, e.g. the unicycle's head-on line), through the
episode core, and reports per case the unsafe episodes, infeasible steps, fallback steps
by kind, the mean change to the nominal input and the filter's time per call. Optional
rows for planners and policies (``--agents GMPC-CBF,MPPI-CBF,SAC-CBF,...``) run on fewer
episodes from the env's starts and the head-on line; optional rows for the perturbation
scenarios (``--scenarios disturbed,mismatch,noisy``: the random and adversarial controllers
behind the robust filter under each task's scenario env options) and for envs the project does
not own (``--user-systems pendulum,pendulum_tight``: Gymnasium's ``Pendulum-v1`` with an angle
limit and each filter variant of :mod:`agents.harness.user_systems`).

Usage::

    python scripts/stress_filter.py                          # the benchmark: 10,000 episodes per case
    python scripts/stress_filter.py --episodes 1000 --workers 2 --out results/stress/n1000
    python scripts/stress_filter.py --episodes 1000 --barrier-form paper --tasks unicycle
    python scripts/stress_filter.py --no-controller-cases --agents GMPC-CBF,MPPI-CBF,SAC-CBF,PPO-CBF \
        --agent-episodes 100
    python scripts/stress_filter.py --episodes 3 --tasks unicycle --out /tmp/stress   # smoke run
    python scripts/stress_filter.py --episodes 1000 --tasks multirobot --env-kwargs '{"n_robots": 8}'
    python scripts/stress_filter.py --no-controller-cases --scenarios mismatch --scenario-episodes 1000
    python scripts/stress_filter.py --no-controller-cases --user-systems pendulum --user-episodes 1000

Writes, into ``--out``: ``summary.json`` (the config, the command, the machine's load
average, one summary per case; rewritten as each case finishes), ``summary.md`` (the
table), for every unsafe episode ``unsafe/<case>_ep<i>.json`` (its start, states,
nominal and applied inputs, fallback per step: :func:`agents.harness.stress.replay`), and
with ``--records`` the per-episode JSON Lines ``records/<case>.jsonl`` (a rerun with the
same options resumes from them). ``--workers N`` runs N cases at a time in separate
processes (one torch thread each, ``--threads``); the results do not depend on it.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

import safe_nav_envs
from agents.harness.config_cli import parse_config
from agents.harness.experiments import comparison_tasks
from agents.harness.methods import parse_method
from agents.harness.stress import (
    SCENARIO_METHODS,
    StressCase,
    StressSummary,
    agent_cases,
    controller_cases,
    replay,
    run_case,
    scenario_cases,
    table_markdown,
)
from agents.harness.user_systems import USER_SYSTEMS, UserCase, run_user_case
from agents.planning import check_count

__all__ = ["StressSuiteConfig", "main", "parse_args", "run"]


@dataclass(frozen=True)
class StressSuiteConfig:
    """One run of the stress suite.

    Attributes:
        episodes: Episodes per (task, stress controller, start set); the issue's bar is 10,000.
        seed: Run seed; episode ``i`` of every case uses ``episode_seed(seed, i)``.
        tasks: Task short names or ids to run (empty: every registered task).
        controller_cases: Run the stress controllers' cases (``--no-nominal`` before the rename).
        controllers: Stress controllers to run (empty: each task's every one; ``--nominals``
            before the rename).
        start_sets: Start sets of the stress controllers' cases (empty: each task's every one).
        barrier_form: The filter's ``barrier_form`` for every case (none: each task's default).
        env_kwargs: Further ``gym.make`` arguments of every case's env, a JSON object (e.g.
            ``{"n_robots": 8}``; empty: the registered envs).
        agents: Planner and policy rows, comparison method names (e.g. ``GMPC-CBF,SAC-shielded-CBF``;
            policies that are not shipped for a task are skipped; empty: none).
        agent_episodes: Episodes per agent row.
        agent_start_sets: Start sets of the agent rows (those a task lacks are skipped).
        scenarios: Perturbation scenarios whose cases to run (e.g. ``disturbed,mismatch,noisy``; each
            task's ``Experiment.scenarios`` env options; empty: none).
        scenario_methods: The methods of the scenario cases (default: the random and adversarial
            controllers behind the robust filter).
        scenario_episodes: Episodes per scenario case.
        scenario_env_kwargs: More scenario cases: a JSON list of ``gym.make`` argument objects, each
            run with every scenario method on every selected task (e.g.
            ``[{"perturbations": {"model_mismatch": {"mass": 0.8}}}]`` with ``--tasks quadrotor``:
            the stress controllers under other mismatches of the box).
        filter_overrides: ``SafetyFilterConfig`` fields to replace in every filtered SafeNav case's filter,
            a JSON object (e.g. ``{"backup_blend": []}``: the filter without backup blends); the case
            labels and the table's filter column carry them; empty: the experiments' filters. The user
            systems' filters are their variants' own.
        user_systems: Envs the project does not own (``agents.harness.user_systems.USER_SYSTEMS``:
            ``pendulum``, ``pendulum_tight``), each with every filter variant and stress controller.
        user_episodes: Episodes per user-system case.
        user_variants: The filter variants of the user systems to run (empty: every one).
        user_plants: The user systems' cases again with the true plant's parameters scaled: a JSON list
            of objects ``attribute -> factor`` on ``env.unwrapped`` (e.g. ``[{"m": 1.2, "l": 0.8}]``:
            the pendulum's mass and length, which its ``box`` variant certifies for +-20 %).
        compile: ``torch.compile`` the planners (a one-off build per machine, then faster steps;
            DECISIONS.md#planner-compile-time).
        num_envs: Envs stepped together in the stress controllers' and planners' cases
            (``gym.make_vec`` behind ``wrappers.VectorCBFSafetyFilter``, run by
            ``agents.harness.episodes.evaluate`` on a vector env: the records of the one-env loop, 10-50x
            faster); 0: one env after the other (policies always are). Records written one
            way do not resume the other (another env description).
        workers: Cases run at a time, each in its own process.
        threads: Torch threads per process.
        out: Output folder.
        records: Also write per-episode JSON Lines under ``out/records`` (resumable; ~3 KB per episode).
        max_traces: Unsafe episodes replayed and saved per case.
    """

    episodes: int = 10_000
    seed: int = 0
    tasks: tuple[str, ...] = ()
    controller_cases: bool = True
    controllers: tuple[str, ...] = ()
    start_sets: tuple[str, ...] = ()
    barrier_form: str | None = None
    env_kwargs: str = ""
    agents: tuple[str, ...] = ()
    agent_episodes: int = 100
    agent_start_sets: tuple[str, ...] = ("env", "head_on")
    scenarios: tuple[str, ...] = ()
    scenario_methods: tuple[str, ...] = SCENARIO_METHODS
    scenario_episodes: int = 1000
    scenario_env_kwargs: str = ""
    filter_overrides: str = ""
    user_systems: tuple[str, ...] = ()
    user_episodes: int = 1000
    user_variants: tuple[str, ...] = ()
    user_plants: str = ""
    compile: bool = False
    num_envs: int = 1000
    workers: int = 1
    threads: int = 1
    out: str = "results/stress"
    records: bool = False
    max_traces: int = 10

    def __post_init__(self) -> None:
        for name in ("episodes", "agent_episodes", "scenario_episodes", "user_episodes", "workers", "threads"):
            check_count(name, getattr(self, name), 1)
        check_count("max_traces", self.max_traces, 0)
        check_count("num_envs", self.num_envs, 0)
        self.env_kwargs_dict()  # raises ValueError on a bad JSON object
        self.filter_overrides_dict()
        self.scenario_env_kwargs_list()
        self.user_plants_list()
        for task in self.tasks:
            safe_nav_envs.get_profile(task)  # raises ValueError naming the registered tasks
        selected = [p.task_class for p in safe_nav_envs.profiles() if not self.tasks or p.short in self._shorts()]
        for name, given, known in (
            ("controllers", self.controllers, {n for c in selected for n in c.STRESS_CONTROLLERS}),
            ("start_sets", self.start_sets, {n for c in selected for n in c.START_SETS}),
            # Agent rows skip the start sets a task lacks: only a name no registered task has is an error.
            (
                "agent_start_sets",
                self.agent_start_sets,
                {n for p in safe_nav_envs.profiles() for n in p.task_class.START_SETS},
            ),
        ):
            unknown = sorted(set(given) - known)
            if unknown:
                raise ValueError(f"{name}: unknown {unknown}; the selected tasks have {sorted(known)}")
        known_variants = {v for name in self.user_systems if name in USER_SYSTEMS for v in USER_SYSTEMS[name].variants}
        if self.user_variants and not set(self.user_variants) <= known_variants:
            raise ValueError(f"user_variants: unknown {sorted(set(self.user_variants) - known_variants)}")
        unknown_systems = sorted(set(self.user_systems) - set(USER_SYSTEMS))
        if unknown_systems:
            raise ValueError(f"user_systems: unknown {unknown_systems}; known: {sorted(USER_SYSTEMS)}")
        if not self.cases():
            raise ValueError("no case to run: check tasks, controllers, start_sets, agents, scenarios and user_systems")

    def env_kwargs_dict(self) -> dict[str, Any]:
        """:attr:`env_kwargs` parsed; raises ``ValueError`` unless it is empty or a JSON object."""
        return _json_object("env_kwargs", self.env_kwargs)

    def filter_overrides_dict(self) -> dict[str, Any]:
        """:attr:`filter_overrides` parsed; raises ``ValueError`` unless it is empty or a JSON object."""
        return _json_object("filter_overrides", self.filter_overrides)

    def scenario_env_kwargs_list(self) -> list[dict[str, Any]]:
        """:attr:`scenario_env_kwargs` parsed; raises ``ValueError`` unless it is empty or a JSON list of objects."""
        return _json_objects("scenario_env_kwargs", self.scenario_env_kwargs)

    def user_plants_list(self) -> list[dict[str, float]]:
        """:attr:`user_plants` parsed; raises ``ValueError`` unless it is empty or a JSON list of objects."""
        return _json_objects("user_plants", self.user_plants)

    def _shorts(self) -> set[str]:
        return {safe_nav_envs.get_profile(t).short for t in self.tasks}

    def cases(self) -> list[StressCase | UserCase]:
        """Every case of this run in table order: the stress controllers' cases, agent rows, scenarios, user systems."""
        cases: list[StressCase | UserCase] = []
        if self.controller_cases:
            cases += controller_cases(
                self.episodes,
                self.seed,
                tasks=self.tasks,
                controllers=self.controllers,
                start_sets=self.start_sets,
                barrier_form=self.barrier_form,
                env_kwargs=self.env_kwargs_dict(),
            )
        if self.agents:
            cases += agent_cases(
                self.agent_episodes,
                self.seed,
                methods=self.agents,
                tasks=self.tasks,
                start_sets=self.agent_start_sets,
                barrier_form=self.barrier_form,
                env_kwargs=self.env_kwargs_dict(),
            )
        if self.scenarios:
            cases += scenario_cases(
                self.scenario_episodes, self.seed, tasks=self.tasks, scenarios=self.scenarios,
                methods=self.scenario_methods,
            )  # fmt: skip
        for kwargs in self.scenario_env_kwargs_list():
            for profile in safe_nav_envs.profiles() if self.tasks else comparison_tasks():
                if self.tasks and profile.short not in self._shorts():
                    continue
                n, seed = self.scenario_episodes, self.seed
                cases += [StressCase(profile.short, m, "env", n, seed, None, kwargs) for m in self.scenario_methods]
        overrides = self.filter_overrides_dict()
        if overrides:
            cases = [
                replace(c, filter_overrides=overrides)
                if isinstance(c, StressCase) and parse_method(c.method).filtered
                else c
                for c in cases
            ]
        for name in self.user_systems:
            system = USER_SYSTEMS[name]
            for plant in [{}, *self.user_plants_list()]:
                for variant in (v for v in system.variants if not self.user_variants or v in self.user_variants):
                    for controller in system.nominals:
                        cases.append(UserCase(name, variant, controller, self.user_episodes, self.seed, plant=plant))
        return cases


def _json_object(name: str, text: str) -> dict[str, Any]:
    """``text`` as a JSON object (``{}`` when empty).

    Raises:
        ValueError: naming ``name``: not JSON, or not an object.
    """
    if not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{name} must be a JSON object, got {text!r}: {err}") from err
    if not isinstance(value, dict):
        raise ValueError(f"{name} must be a JSON object, got {text!r}")
    return value


def _json_objects(name: str, text: str) -> list[dict[str, Any]]:
    """``text`` as a JSON list of objects (``[]`` when empty).

    Raises:
        ValueError: naming ``name``: not JSON, or not a list of objects.
    """
    if not text.strip():
        return []
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{name} must be a JSON list of objects: {err}") from err
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ValueError(f"{name} must be a JSON list of objects, got {text!r}")
    return value


def _cost(case: StressCase | UserCase) -> float:
    """A rough relative cost, to start the longest cases first: steps x state size, x10 for planners and policies."""
    if isinstance(case, UserCase):
        return case.episodes * 200 * 2
    profile = safe_nav_envs.get_profile(case.task)
    controller = case.method.removesuffix("-CBF") in profile.task_class.STRESS_CONTROLLERS
    nx = getattr(profile.task_class, "nx", 1)  # a class attribute, except for tasks whose size is an argument
    return case.episodes * profile.max_episode_steps * nx * (1 if controller else 10)


def _work(job: tuple[int, StressCase | UserCase, StressSuiteConfig]) -> tuple[int, StressSummary, list[dict[str, Any]]]:
    """Run one case (in a worker process or inline) and replay its first unsafe episodes (SafeNav cases)."""
    index, case, cfg = job
    torch.set_num_threads(cfg.threads)
    if isinstance(case, UserCase):
        return index, run_user_case(case), []
    jsonl = Path(cfg.out) / "records" / f"{case.slug}.jsonl" if cfg.records else None
    summary, _ = run_case(case, compile=cfg.compile, jsonl_path=jsonl, num_envs=cfg.num_envs or None)
    traces = [replay(case, i, compile=cfg.compile).to_dict() for i in summary.unsafe[: cfg.max_traces]]
    return index, summary, traces


def _write(cfg: StressSuiteConfig, command: str, summaries: dict[int, StressSummary], started: float) -> None:
    out = Path(cfg.out)
    ordered = [summaries[i] for i in sorted(summaries)]
    data = {
        "config": asdict(cfg),
        "command": command,
        "load_average": list(os.getloadavg()),
        "wall_time_s": time.perf_counter() - started,
        "cases": [s.to_dict() for s in ordered],
    }
    (out / "summary.json").write_text(json.dumps(data, indent=1) + "\n")
    (out / "summary.md").write_text(f"`{command}`\n\n" + table_markdown(ordered))


def run(cfg: StressSuiteConfig, command: str = "") -> list[StressSummary]:
    """Run every case of ``cfg``, writing the results as they come; returns the summaries in table order."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    cases = cfg.cases()
    jobs = sorted(((i, c, cfg) for i, c in enumerate(cases)), key=lambda job: -_cost(job[1]))
    summaries: dict[int, StressSummary] = {}
    started = time.perf_counter()
    print(f"{len(cases)} cases, {cfg.workers} worker(s); writing to {out}", flush=True)
    results: Iterator[tuple[int, StressSummary, list[dict[str, Any]]]]
    if cfg.workers == 1:
        results = map(_work, jobs)
        pool = None
    else:
        pool = multiprocessing.get_context("spawn").Pool(min(cfg.workers, len(jobs)))
        results = pool.imap_unordered(_work, jobs)
    try:
        for index, summary, traces in results:
            summaries[index] = summary
            for trace in traces:  # replays of SafeNav cases only (a user system's case has none)
                path = out / "unsafe" / f"{getattr(cases[index], 'slug', index)}_ep{trace['episode']}.json"
                path.parent.mkdir(exist_ok=True)
                path.write_text(json.dumps(trace) + "\n")
            flag = f"  UNSAFE episodes {list(summary.unsafe)}" if summary.unsafe_episodes else ""
            print(
                f"[{len(summaries)}/{len(cases)}] {cases[index].label}: {summary.unsafe_episodes} unsafe of "
                f"{summary.episodes}, {summary.infeasible_steps} infeasible steps, fallbacks "
                f"{summary.fallback_steps}, {summary.wall_time_s:.1f} s{flag}",
                flush=True,
            )
            _write(cfg, command, summaries, started)
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    ordered = [summaries[i] for i in sorted(summaries)]
    print()
    print(table_markdown(ordered), end="")
    return ordered


def parse_args(argv: Sequence[str] | None = None) -> StressSuiteConfig:
    """Parse the command line into a :class:`StressSuiteConfig` (options generated from its fields).

    Raises:
        SystemExit: Status 2 on a bad argument, naming it.
    """
    return parse_config(StressSuiteConfig, _renamed_flags(list(sys.argv[1:] if argv is None else argv)), doc=__doc__)


#: Flags of the options renamed with the glossary ("nominal" names the unfiltered action only), kept one release.
_RENAMED_FLAGS = {
    "--nominals": "--controllers",
    "--nominal": "--controller-cases",
    "--no-nominal": "--no-controller-cases",
}


def _renamed_flags(argv: list[str]) -> list[str]:
    """``argv`` with each renamed flag replaced by its new name (a warning on stderr names both)."""
    out = []
    for arg in argv:
        flag, eq, value = arg.partition("=")
        if flag in _RENAMED_FLAGS:
            print(f"warning: {flag} is deprecated: use {_RENAMED_FLAGS[flag]}", file=sys.stderr)
            arg = _RENAMED_FLAGS[flag] + eq + value
        out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    cfg = parse_args(argv)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        run(cfg, shlex.join(["python", "scripts/stress_filter.py", *argv_list]))
    except KeyboardInterrupt:
        return 130
    return 0

