"""The paper's comparison: methods, their envs, one run per (task, method), Table I.

A *method* is an agent plus which CBF filter, if any, sits between it and the
env: none, the env's default filter (``-CBF``: the backup-set CBF of the
shipped tasks), the same filter made robust to a disturbance bound (``-RCBF``:
``SafetyFilterConfig(disturbance_bound=experiment.robust_bound)``) or the task's
explicit paper barriers (``-HOCBF``: the env made with
``barrier_form=profile.hocbf_form``). A *scenario* (``Experiment.scenarios``:
``nominal``, and for the shipped tasks ``disturbed``, ``mismatch``, ``noisy``) is
the set of env options every method of a run is evaluated under. The rows are the paper's four with
either filter (GMPC, MPPI, MPPI-HOCBF, GMPC-HOCBF, MPPI-CBF, GMPC-CBF), the
shipped RL policies with and without each filter, and the tasks' nominal
stress-test controllers (``random``, ``adversarial``, ...). The tasks are the
registered profiles (:func:`safe_nav_envs.profiles`); per-task settings of a
method come from its experiment's ``method_overrides`` (:mod:`agents.harness.experiments`;
a ``-HOCBF`` method takes its ``-CBF`` twin's).
:func:`agents.harness.tables.filter_change_markdown` sets each ``-CBF`` row against its ``-HOCBF``
twin. Every method of a task is evaluated by
:func:`agents.harness.episodes.evaluate` on the same episode starts, in an env made
with ``terminate_on_collision=False`` so that unsafe episodes run to the end
and their cost is comparable (the paper's Table I reads the cost of safe
episodes).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
from gymnasium.vector import VectorEnv

from agents.base import Agent
from agents.harness import distributed
from agents.harness.distributed import Execution
from agents.harness.episodes import BatchPlanner
from agents.harness.experiments import NOMINAL_SCENARIO, Experiment, experiment_for
from agents.harness.methods import Method, config_class, make_agent, method_names, parse_method
from agents.harness.records import RecordsFile
from agents.harness.summary import EvaluationResult
from safe_nav_envs import TaskProfile

__all__ = [
    "DEFAULT_METHODS",
    "SCENARIO_METHODS",
    "Method",
    "build",
    "build_vector",
    "check_filter_overrides",
    "config_class",
    "method_names",
    "methods_for",
    "parse_method",
    "records_identity",
    "run_comparison",
]


#: The default execution: every episode in this process, one after the other.
SERIAL = Execution()


#: The default ``safe-nav compare`` rows: the paper's four with its barriers (as Table I), the
#: planners with the default filter, then the RL policies, each ``-HOCBF`` row beside its ``-CBF`` twin.
#: The ``-HOCBF`` rows exist on the tasks whose profile has a ``hocbf_form``. The IPOPT anchor
#: (``IPOPT``, ``IPOPT-CBF``) is not among them: ``--methods`` selects it (DECISIONS.md#ipopt-baseline).
DEFAULT_METHODS: tuple[str, ...] = (
    "GMPC",
    "MPPI",
    "MPPI-HOCBF",
    "GMPC-HOCBF",
    "MPPI-CBF",
    "GMPC-CBF",
    "SAC",
    "SAC-HOCBF",
    "SAC-CBF",
    "SAC-shielded-HOCBF",
    "SAC-shielded-CBF",
    "PPO",
    "PPO-HOCBF",
    "PPO-CBF",
    "PPO-shielded-HOCBF",
    "PPO-shielded-CBF",
)


#: The default rows of ``safe-nav compare --scenario NAME``: the unfiltered planners, then every
#: filtered method with the default filter (``-CBF``) and the robust one (``-RCBF``) side by side,
#: the uniformly random and adversarial stress controllers first (the filter's stress tests).
SCENARIO_METHODS: tuple[str, ...] = (
    "GMPC",
    "MPPI",
    "random-CBF",
    "random-RCBF",
    "adversarial-CBF",
    "adversarial-RCBF",
    "MPPI-CBF",
    "MPPI-RCBF",
    "GMPC-CBF",
    "GMPC-RCBF",
    "SAC-CBF",
    "SAC-RCBF",
    "SAC-shielded-CBF",
    "SAC-shielded-RCBF",
    "PPO-CBF",
    "PPO-RCBF",
    "PPO-shielded-CBF",
    "PPO-shielded-RCBF",
)


def methods_for(task: TaskProfile | Experiment, names: Sequence[str] = DEFAULT_METHODS) -> list[Method]:
    """The methods of ``names`` that exist for ``task`` (a registered task's experiment, or the one given).

    A kind's methods where its :attr:`~agents.harness.methods.AgentKind.available` says so
    (a policy where one is shipped for the task; planners and stress controllers everywhere),
    ``-HOCBF`` methods if the profile has a ``hocbf_form``, ``-RCBF`` ones if the experiment has
    a ``robust_bound``.
    """
    experiment = _experiment(task)
    profile = experiment.profile
    methods = [parse_method(n) for n in names]
    return [
        m
        for m in methods
        if _has_filter(m, experiment) and (m.kind.available is None or m.kind.available(profile, m))
    ]


def _has_filter(method: Method, experiment: Experiment) -> bool:
    """Whether the experiment's task has ``method``'s filter.

    A ``-HOCBF`` method needs a ``hocbf_form``, a ``-RCBF`` one a ``robust_bound > 0``.
    """
    if method.explicit_barriers:
        return experiment.profile.hocbf_form is not None
    return not method.robust or experiment.robust_bound > 0


def build(
    method: Method,
    task: str | TaskProfile | Experiment,
    env_kwargs: Mapping[str, Any] | None = None,
    agent_overrides: Mapping[str, Any] | None = None,
    compile: bool = False,
    filter_overrides: Mapping[str, Any] | None = None,
) -> tuple[Agent, gym.Env]:
    """Make the env (filtered if the method says so) and the agent for ``method``.

    A ``-CBF`` method gets ``CBFSafetyFilter`` of the env's default
    ``barrier_form``; a ``-HOCBF`` method (:attr:`Method.explicit_barriers`) the
    env made with ``barrier_form=profile.hocbf_form``, so the same wrapper
    enforces the task's explicit paper barriers. The agent's config takes the
    experiment's ``method_overrides`` under :attr:`Method.overrides_name` (a
    ``-HOCBF`` method's ``-CBF`` twin), then those under its own name, then
    ``agent_overrides``.

    Args:
        method: The method.
        task: A registered task's profile, id or short name (its registered experiment's settings,
            :func:`~agents.harness.experiments.experiment_for`), or an
            :class:`~agents.harness.experiments.Experiment` whose settings to use instead.
        env_kwargs: Extra ``gym.make`` arguments (e.g. ``barrier_alpha``); a
            ``barrier_form`` here wins over the one a ``-HOCBF`` method sets.
        agent_overrides: Config fields of the agent to replace (e.g. ``penalty_weight``),
            on top of the experiment's ``method_overrides`` for this method.
        compile: GMPC and MPPI on the torch backend (``agent_overrides={"backend": "torch"}``):
            ``torch.compile`` the solver (fast steps after a one-off compile, cached on disk by
            torch); ignored otherwise (their default backend is the generated C kernel, compiled
            already, DECISIONS.md#gmpc-native; IPOPT and the policies have nothing to compile).
        filter_overrides: ``SafetyFilterConfig`` fields of a filtered method's filter to
            replace (e.g. ``disturbance_bound`` of a ``-RCBF`` row, for a sweep).

    Returns:
        ``(agent, env)``; the env is made with ``terminate_on_collision=False``.

    Raises:
        ValueError: an unknown task, config field or stress controller; overrides for a policy;
            a ``-HOCBF`` method on a task whose profile has no ``hocbf_form``; filter overrides
            for an unfiltered method or an unknown filter field; a bad IPOPT option.
        agents.nlp.CasadiMissingError: an ``IPOPT`` method without CasADi (an ``ImportError`` naming
            the ``nlp`` extra).
    """
    from wrappers import CBFSafetyFilter

    experiment = _experiment(task)
    env: gym.Env = gym.make(experiment.task, **_env_kwargs(method, experiment, env_kwargs))
    if method.filtered:
        env = CBFSafetyFilter(env, config=_filter_config(method, experiment, filter_overrides))
    try:
        return _agent(method, experiment, env, agent_overrides, compile), env
    except (ValueError, ImportError):
        env.close()
        raise


def build_vector(
    method: Method,
    task: str | TaskProfile | Experiment,
    num_envs: int,
    env_kwargs: Mapping[str, Any] | None = None,
    agent_overrides: Mapping[str, Any] | None = None,
    compile: bool = False,
    filter_overrides: Mapping[str, Any] | None = None,
) -> tuple[BatchPlanner, VectorEnv]:
    """:func:`build` on ``gym.make_vec(profile.id, num_envs)``: a batch planner and the vector env.

    The filter is ``wrappers.VectorCBFSafetyFilter`` (the single filter's decisions, one batched
    call per step); the agent is built as by :func:`build` and must plan batches (GMPC, MPPI, a
    stress controller), for :func:`agents.harness.episodes.evaluate` on a vector env.

    Raises:
        ValueError: as :func:`build`; a policy method (policies act per env).
    """
    from wrappers import VectorCBFSafetyFilter

    if not method.kind.batched:
        raise ValueError(
            f"method {method.name}: {method.kind.display} acts per env (no batched plan); "
            "run it with build() and evaluate()"
        )
    experiment = _experiment(task)
    env: VectorEnv = gym.make_vec(experiment.task, num_envs=num_envs, **_env_kwargs(method, experiment, env_kwargs))
    if method.filtered:
        env = VectorCBFSafetyFilter(env, config=_filter_config(method, experiment, filter_overrides))
    try:
        agent = _agent(method, experiment, env, agent_overrides, compile)
    except (ValueError, ImportError):
        env.close()
        raise
    assert isinstance(agent, BatchPlanner)
    return agent, env


def _experiment(task: str | TaskProfile | Experiment) -> Experiment:
    """``task`` itself if an :class:`Experiment`, else the registered task's experiment."""
    return task if isinstance(task, Experiment) else experiment_for(task)


def _env_kwargs(method: Method, experiment: Experiment, env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """``gym.make`` arguments of ``method`` on the experiment's task (see :func:`build`)."""
    profile = experiment.profile
    kwargs: dict[str, Any] = {"terminate_on_collision": False}
    if method.explicit_barriers:
        if profile.hocbf_form is None:
            raise ValueError(f"method {method.name}: task {profile.id} has no paper barriers (TaskProfile.hocbf_form)")
        kwargs["barrier_form"] = profile.hocbf_form
    if method.robust and experiment.robust_bound <= 0:
        raise ValueError(f"method {method.name}: task {profile.id} has no robust filter (Experiment.robust_bound)")
    return {**kwargs, **dict(env_kwargs or {})}


def check_filter_overrides(method: Method, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """``overrides`` as ``SafetyFilterConfig`` fields of ``method``'s filter, lists stored as tuples.

    The one check of a filter override (:func:`build`'s ``filter_overrides``, the stress suite's
    cases); ``None`` or empty gives ``{}``.

    Raises:
        ValueError: not a mapping, overrides for an unfiltered method, a field ``SafetyFilterConfig``
            lacks, or a value it refuses (naming it).
    """
    from wrappers import SafetyFilterConfig

    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise ValueError(f"filter_overrides must be a mapping of SafetyFilterConfig fields, got {overrides!r}")
    if not overrides:
        return {}
    if not method.filtered:
        raise ValueError(f"method {method.name} has no filter to take {sorted(overrides)}: need a filtered method")
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(SafetyFilterConfig)})
    if unknown:
        raise ValueError(f"filter overrides {unknown} are no SafetyFilterConfig fields")
    out: dict[str, Any] = {str(k): tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    SafetyFilterConfig(**out)  # a bad value: its own ValueError, naming the field
    return out


def _filter_config(method: Method, experiment: Experiment, overrides: Mapping[str, Any] | None = None) -> Any:
    """The filter config of ``method``: the default one, the robust one (``-RCBF``), then ``overrides``.

    Raises:
        ValueError: as :func:`check_filter_overrides`.
    """
    from wrappers import SafetyFilterConfig

    fields: dict[str, Any] = {}
    if method.robust:
        fields = {"disturbance_bound": experiment.robust_bound, "parameter_box": experiment.robust_parameters}
    fields.update(check_filter_overrides(method, overrides))
    return SafetyFilterConfig(**fields)


def _agent(
    method: Method,
    experiment: Experiment,
    env: gym.Env | VectorEnv,
    agent_overrides: Mapping[str, Any] | None,
    compile: bool,
) -> Agent:
    """The agent of ``method`` for ``env`` (its task model at ``env.unwrapped.task``; see :func:`build`)."""
    tuned = experiment.method_overrides
    overrides = {
        **tuned.get(method.overrides_name, {}),
        **tuned.get(method.name, {}),
        **dict(agent_overrides or {}),
    }
    return make_agent(method, experiment.profile, env, overrides, compile)


def records_identity(method: Method, task: TaskProfile) -> dict[str, str]:
    """What a records file of ``method`` on ``task`` says it holds: its sidecar's ``method`` and ``task``.

    A resume compares them with the sidecar, and so does reading the records back
    (``safe-nav compare --from-records``), so records copied under another method's name are refused.
    """
    return {"method": method.name, "task": task.id}


def run_comparison(
    tasks: Sequence[TaskProfile],
    methods: Sequence[Method] | None,
    n_episodes: int,
    seed: int,
    out_dir: Path,
    progress: Callable[[str], Callable[[Iterable[int]], Iterable[int]]] | None = None,
    record_trajectory: bool = False,
    compile: bool = False,
    scenario: str = NOMINAL_SCENARIO,
    default_methods: Sequence[str] = DEFAULT_METHODS,
    execution: Execution = SERIAL,
    adopt_records: bool = False,
) -> dict[str, dict[str, EvaluationResult]]:
    """Evaluate every method on every task, streaming records to ``out_dir/SHORT/METHOD.jsonl``.

    ``methods=None`` runs :func:`methods_for` each task with ``default_methods`` (the
    rows of it that exist for the task); of explicit ``methods``, a ``-HOCBF`` one is
    left out on a task without paper barriers (``TaskProfile.hocbf_form``) and a
    ``-RCBF`` one on a task without a robust filter (``Experiment.robust_bound``), as
    the default rows are. Every env is made with the env options of ``scenario``
    (``Experiment.scenarios``). A rerun with the same ``out_dir`` resumes: finished
    episodes are read back, not run again. ``compile`` is passed to :func:`build`.
    ``execution``: serial in this process (the default) or on Ray workers
    (:mod:`agents.harness.distributed`; the same records but for their timing fields).
    Each records file's sidecar names its method and task (a resume checks them);
    ``adopt_records`` takes files without a sidecar, or with another one, as these runs'
    (:class:`~agents.harness.records.RecordsFile`).

    Returns:
        ``results[profile.id][method.name]``.

    Raises:
        ValueError: a task has no scenario ``scenario`` (the message lists its scenarios).
        RecordsMismatchError: a records file holds another run's episodes, or records without a sidecar.
    """
    for profile in tasks:
        scenarios = experiment_for(profile).scenarios
        if scenario not in scenarios:
            raise ValueError(f"task {profile.id} has no scenario {scenario!r}; it has {', '.join(scenarios)}")
    results: dict[str, dict[str, EvaluationResult]] = {}
    for profile in tasks:
        results[profile.id] = {}
        env_kwargs = experiment_for(profile).scenarios[scenario].env_kwargs
        if methods is None:
            rows = methods_for(profile, default_methods)
        else:
            rows = [m for m in methods if _has_filter(m, experiment_for(profile))]
        for method in rows:
            # A picklable factory (the profile by id, plain dicts): a Ray worker builds the same agent and env.
            factory = functools.partial(build, method, profile.id, env_kwargs=dict(env_kwargs), compile=compile)
            label = f"{profile.short} {method.name}"
            results[profile.id][method.name] = distributed.run(
                factory,
                n_episodes,
                seed,
                execution=execution,
                jsonl_path=RecordsFile(
                    out_dir / profile.short / f"{method.slug}.jsonl", records_identity(method, profile), adopt_records
                ),
                record_trajectory=record_trajectory,
                progress=False if progress is None else progress(label),
            )
    return results
