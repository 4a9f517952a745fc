"""The method registry: every agent kind the comparison can run, and the method names parsed against it.

A *method* is an agent kind plus which CBF filter, if any, sits between it and the env:
``AGENT[-shielded][-CBF|-HOCBF|-RCBF]``. The agent kinds are registered here, one
:class:`AgentKind` each (its name, how to make it, its config class, whether it plans
batches, how figures draw it), so that a new comparison row is one :func:`register_agent_kind`
call and every consumer (the comparison, the CLI's ``--methods``, the figures, the stress
suite, the vector path) finds it:

>>> from agents.harness.methods import agent_kind, parse_method
>>> parse_method("gmpc-cbf").name, agent_kind("gmpc").batched
('GMPC-CBF', True)

The shipped kinds are the planners ``GMPC``, ``MPPI`` and ``IPOPT`` (the NLP anchor, the
``nlp`` extra), the shipped RL policies ``SAC`` and ``PPO`` (with their ``-shielded``
variants), and the tasks' *stress controllers* (``TaskModel.STRESS_CONTROLLERS``: ``random``,
``adversarial``, ...), one kind per name a registered task declares, made on demand.

A kind registered in a test or a notebook exists in that process only: a Ray worker
(``--workers``) makes its agents from the kinds registered when it imports the package, so
a kind meant for distributed runs is registered in an importable module.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from agents.harness.registry import register_unique
from safe_nav_envs import TaskModel, TaskProfile, profiles

if TYPE_CHECKING:
    import gymnasium as gym
    from gymnasium.vector import VectorEnv

    from agents.base import Agent

__all__ = [
    "AgentKind",
    "KindStyle",
    "Method",
    "agent_kind",
    "agent_kinds",
    "config_class",
    "make_agent",
    "method_names",
    "parse_method",
    "register_agent_kind",
    "unregister_agent_kind",
]

_CBF, _HOCBF, _RCBF = "-CBF", "-HOCBF", "-RCBF"
#: The filter suffixes of a name, in :func:`method_names` order: none, the paper's barriers, the default
#: filter, the default filter made robust.
FILTER_SUFFIXES: tuple[str, ...] = ("", _HOCBF, _CBF, _RCBF)

#: ``family`` of an agent kind: where figures put it, and what a method of it may be.
Family = Literal["planner", "policy", "stress"]


@dataclass(frozen=True)
class Method:
    """One row of the comparison.

    Attributes:
        name: Display name, e.g. ``"GMPC-CBF"``, ``"SAC-shielded-HOCBF"`` or ``"random-CBF"``.
        agent: The agent kind's key (:attr:`AgentKind.key`): ``"gmpc"``, ``"mppi"``, ``"ipopt"``,
            ``"sac"``, ``"ppo"``, a stress controller's name (``"random"``) or a registered kind's.
        filtered: Whether a CBF filter corrects the agent's actions at deployment (``-CBF``, ``-HOCBF``, ``-RCBF``).
        shielded: For policies: the one trained with the filter in the loop.
        explicit_barriers: Which filter, when ``filtered``: ``False`` the env's default one
            (``-CBF``, the backup-set CBF of the shipped tasks), ``True`` the task's
            explicit paper barriers (``-HOCBF``: the env made with
            ``barrier_form=TaskProfile.hocbf_form``). Always ``False`` unfiltered.
        robust: The default filter made robust (``-RCBF``): its conditions tightened for
            the disturbance bound ``Experiment.robust_bound`` and the parameter box. Needs
            ``filtered``, not ``explicit_barriers``.
    """

    name: str
    agent: str
    filtered: bool
    shielded: bool = False
    explicit_barriers: bool = False
    robust: bool = False

    def __post_init__(self) -> None:
        if self.explicit_barriers and not self.filtered:
            raise ValueError(f"method {self.name!r}: explicit_barriers needs filtered=True")
        if self.robust and (not self.filtered or self.explicit_barriers):
            raise ValueError(f"method {self.name!r}: robust needs filtered=True and explicit_barriers=False")

    @property
    def paper_barriers(self) -> bool:
        """Deprecated alias of :attr:`explicit_barriers` (one release; ``DeprecationWarning``)."""
        warnings.warn(
            "Method.paper_barriers is deprecated; use Method.explicit_barriers", DeprecationWarning, stacklevel=2
        )
        return self.explicit_barriers

    @property
    def slug(self) -> str:
        """A file-name-safe version of ``name`` (lower case: ``"gmpc-hocbf"``)."""
        return self.name.lower().replace("(", "").replace(")", "").replace(" ", "-")

    @property
    def overrides_name(self) -> str:
        """The first ``method_overrides`` key: a ``-HOCBF`` or ``-RCBF`` method's ``-CBF`` twin, else ``name``.

        Both are the same tuned agent under another filter; an entry under the method's
        own name goes on top (the unicycle's ``GMPC-HOCBF`` has one: a weaker penalty on
        ``l(x)`` than GMPC-CBF's).
        """
        if self.explicit_barriers:
            return self.name[: -len(_HOCBF)] + _CBF
        return self.name[: -len(_RCBF)] + _CBF if self.robust else self.name

    @property
    def without_filter(self) -> Method:
        """The same agent (and ``-shielded`` variant) unfiltered: ``SAC-shielded-CBF`` -> ``SAC-shielded``.

        The one definition of a filtered method's *unfiltered counterpart*, the reference of the
        price of safety (:mod:`agents.harness.price_of_safety`) and of the paired comparisons;
        an unfiltered method is its own.
        """
        if not self.filtered:
            return self
        name = self.kind.display + ("-shielded" if self.shielded else "")
        return Method(name, self.agent, filtered=False, shielded=self.shielded)

    @property
    def kind(self) -> AgentKind:
        """The registered :class:`AgentKind` of :attr:`agent`."""
        return agent_kind(self.agent)


@dataclass(frozen=True)
class KindStyle:
    """How figures draw an agent kind's methods (:func:`agents.harness.figures.method_style`).

    Attributes:
        marker: A matplotlib marker, one shape per kind.
        colors: ``(filtered, shielded) -> "#rrggbb"``; a variant without an entry is drawn grey.
    """

    marker: str
    colors: Mapping[tuple[bool, bool], str]


#: ``make(env, config, method, profile) -> Agent``: an agent for ``env`` (its task model at
#: ``env.unwrapped.task``; a vector env when the kind is ``batched``), ``config`` the kind's
#: config (``None`` for a kind without one).
AgentFactory = Callable[..., "Agent"]


@dataclass(frozen=True)
class AgentKind:
    """One kind of agent the comparison can run: a registration of :func:`register_agent_kind`.

    Attributes:
        key: The lower-case name in method names (``"gmpc"``: ``GMPC-CBF``), ``[a-z0-9_]+``.
        display: How the kind is written in tables (``"GMPC"``; the stress controllers as their key).
        family: ``"planner"`` (plans from the task model), ``"policy"`` (a learned policy) or
            ``"stress"`` (a task's stress controller); figures panel by it.
        make: The factory, see :data:`AgentFactory`.
        config: A zero-argument callable returning the kind's frozen config dataclass (imported
            lazily: an optional extra is imported only when its kind is used), or ``None``: the
            kind takes no config and no overrides.
        batched: Whether its agents plan batches (``plan(x (B, nx)) -> (B, nu)``,
            ``reset(seed=[...])``): the vector path (``build_vector``, ``evaluate`` on a vector env) runs them.
        compiled: Whether ``compile=True`` (``safe-nav compare`` without ``--eager``) sets the
            config's ``compile`` field where the overrides choose ``backend="torch"`` (the
            planners' default backend, ``"auto"``, runs the generated C kernel: compiled already).
        shieldable: Whether ``-shielded`` variants exist (policies trained with the filter in the loop).
        available: ``(profile, method) -> bool``: whether the kind exists on a task (e.g. a
            shipped policy for it); ``None``: on every task. The default rows leave out the
            methods it rejects.
        style: How figures draw it; ``None``: grey, marker ``"X"``.
    """

    key: str
    display: str
    family: Family
    make: AgentFactory
    config: Callable[[], type] | None = None
    batched: bool = True
    compiled: bool = False
    shieldable: bool = False
    available: Callable[[TaskProfile, Method], bool] | None = None
    style: KindStyle | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not self.key or not all(c.islower() or c.isdigit() or c == "_" for c in self.key):
            raise ValueError(f"AgentKind.key must match [a-z0-9_]+, got {self.key!r}")
        if self.family not in ("planner", "policy", "stress"):
            raise ValueError(f"AgentKind.family must be 'planner', 'policy' or 'stress', got {self.family!r}")
        if "-" in self.display or not self.display:
            raise ValueError(f"AgentKind.display must be a non-empty name without '-', got {self.display!r}")


_KINDS: dict[str, AgentKind] = {}


def register_agent_kind(kind: AgentKind, *, replace: bool = False) -> AgentKind:
    """Register ``kind``: its methods (``KIND``, ``KIND-CBF``, ...) parse, build, run and draw.

    Registering an equal kind again is a no-op (a module imported twice).

    Raises:
        ValueError: another kind already holds the key (``replace=True`` replaces it).
    """
    return register_unique(_KINDS, kind.key, kind, "agent kind", replace=replace)


def unregister_agent_kind(key: str) -> AgentKind:
    """Remove the registered kind ``key`` and return it (a test's or a notebook's own kind).

    Raises:
        ValueError: no kind ``key`` is registered (a stress controller is a task's, not a registration).
    """
    if key not in _KINDS:
        raise ValueError(f"no agent kind {key!r} is registered; registered: {', '.join(_KINDS)}")
    return _KINDS.pop(key)


def _stress_names() -> list[str]:
    """The stress controllers of the registered tasks (``TaskModel.STRESS_CONTROLLERS``), the common ones first."""
    names = dict.fromkeys(TaskModel.STRESS_CONTROLLERS)
    for profile in profiles():
        names.update(dict.fromkeys(profile.task_class.STRESS_CONTROLLERS))
    return list(names)


def agent_kinds() -> tuple[AgentKind, ...]:
    """Every kind: the registered ones in registration order, then the registered tasks' stress controllers."""
    extra = [_stress_kind(n) for n in _stress_names() if n not in _KINDS]
    return (*_KINDS.values(), *extra)


def agent_kind(key: str) -> AgentKind:
    """The kind ``key`` (case-insensitive): a registered one or a registered task's stress controller.

    Raises:
        ValueError: no such kind (the message lists the known ones).
    """
    key = key.lower()
    if key in _KINDS:
        return _KINDS[key]
    if key in _stress_names():
        return _stress_kind(key)
    raise ValueError(f"unknown agent kind {key!r}; known: {', '.join(k.key for k in agent_kinds())}")


def parse_method(name: str) -> Method:
    """Parse ``AGENT[-shielded][-CBF|-HOCBF|-RCBF]`` (case-insensitive), e.g. ``"sac-shielded-hocbf"``.

    ``-CBF``: the env's default filter; ``-HOCBF``: the task's paper barriers
    (:attr:`Method.explicit_barriers`); ``-RCBF``: the default filter made robust
    (:attr:`Method.robust`).

    Raises:
        ValueError: an unknown agent kind, or ``-shielded`` on a kind without shielded variants.
    """
    parts = name.strip().lower().split("-")
    paper, robust = parts[-1] == "hocbf", parts[-1] == "rcbf"
    filtered = paper or robust or parts[-1] == "cbf"
    parts = parts[:-1] if filtered else parts
    shielded = len(parts) > 1 and parts[-1] == "shielded"
    parts = parts[:-1] if shielded else parts
    try:
        if len(parts) != 1:
            raise ValueError(name)
        kind = agent_kind(parts[0])
    except ValueError:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(method_names())}") from None
    if shielded and not kind.shieldable:
        raise ValueError(f"method {name!r}: only RL policies come in a shielded-trained variant")
    suffix = (_HOCBF if paper else _RCBF if robust else _CBF) if filtered else ""
    display = kind.display + ("-shielded" if shielded else "") + suffix
    return Method(display, kind.key, filtered, shielded, explicit_barriers=paper, robust=robust)


def method_names() -> list[str]:
    """Every method name :func:`parse_method` accepts, each kind's variants together.

    Per kind: unfiltered, ``-HOCBF``, ``-CBF``, ``-RCBF`` (a ``-HOCBF`` name just before its
    ``-CBF`` twin), and the same for its ``-shielded`` variant if it has one.
    """
    names = []
    for kind in agent_kinds():
        for variant in ("", "-shielded") if kind.shieldable else ("",):
            names += [kind.display + variant + s for s in FILTER_SUFFIXES]
    return names


def config_class(method: Method) -> type | None:
    """The frozen config dataclass of ``method``'s agent (``None`` for a kind that takes no config)."""
    kind = method.kind
    return None if kind.config is None else kind.config()


def make_agent(
    method: Method,
    profile: TaskProfile,
    env: gym.Env | VectorEnv,
    overrides: Mapping[str, Any],
    compile: bool,
) -> Agent:
    """The agent of ``method`` for ``env``, its config the kind's defaults with ``overrides`` on top.

    Raises:
        ValueError: overrides for a kind without a config, or a field its config lacks.
    """
    kind = method.kind
    fields = dict(overrides)
    if compile and kind.compiled and fields.get("backend") == "torch":
        # torch.compile is the torch backend's; the default backend (auto: the native C kernel) is compiled already.
        fields.setdefault("compile", True)
    if kind.config is None:
        if fields:
            raise ValueError(f"method {method.name}: {kind.display} takes no config overrides, got {sorted(fields)}")
        return kind.make(env, None, method, profile)
    return kind.make(env, _config(kind.config(), fields), method, profile)


def _config(cls: type, overrides: Mapping[str, Any]) -> Any:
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


# --- the shipped kinds -----------------------------------------------------------------------------------------------


def _imported(path: str) -> Any:
    """``"module:name"``, imported when first used: an optional extra (``nlp``) only when its kind is."""
    module, name = path.split(":")
    return getattr(importlib.import_module(module), name)


def _from_env(path: str) -> AgentFactory:
    """The factory of a planner class at ``path``: ``Class.from_env(env, config)``."""

    def make(env: Any, config: Any, method: Method, profile: TaskProfile) -> Agent:
        return _imported(path).from_env(env, config)

    return make


def _make_policy(env: Any, config: Any, method: Method, profile: TaskProfile) -> Agent:
    from agents.policy import load_policy

    return load_policy(method.agent, profile.id, shielded=method.shielded, env=env)


def _policy_shipped(profile: TaskProfile, method: Method) -> bool:
    from agents.policy import is_shielded, list_policies

    shipped = {(e["algo"], e["env_id"], is_shielded(e)) for e in list_policies()}
    return (method.agent, profile.id, method.shielded) in shipped


def _make_stress(env: Any, config: Any, method: Method, profile: TaskProfile) -> Agent:
    from agents.stress_agent import StressAgent

    nominals = sorted(env.unwrapped.task.stress_controllers())
    if method.agent not in nominals:
        known = ", ".join([k.key for k in _KINDS.values()] + nominals)
        raise ValueError(f"unknown agent {method.agent!r} for {profile.id}; known: {known}")
    return StressAgent.from_env(env, dataclasses.replace(config, controller=method.agent))


# ColorBrewer shades, picked for contrast on white and against each other (agents/harness/figures.py).
_STRESS_STYLES: dict[str, KindStyle] = {
    "random": KindStyle("P", {(False, False): "#bdbdbd", (True, False): "#252525"}),
    "adversarial": KindStyle("P", {(False, False): "#e6ab02", (True, False): "#a6761d"}),
    "hold_random": KindStyle("P", {(False, False): "#9ecae1", (True, False): "#6a51a3"}),
    "hold_adversarial": KindStyle("P", {(False, False): "#fdae6b", (True, False): "#7f2704"}),
}


def _stress_kind(name: str) -> AgentKind:
    """The kind of the stress controller ``name`` (``TaskModel.stress_controllers``), made on demand."""
    return AgentKind(
        key=name,
        display=name,
        family="stress",
        make=_make_stress,
        config=functools.partial(_imported, "agents.stress_agent:StressAgentConfig"),
        style=_STRESS_STYLES.get(name),
    )


for _kind in (
    AgentKind(
        "gmpc",
        "GMPC",
        "planner",
        _from_env("agents.gmpc:GMPC"),
        functools.partial(_imported, "agents.gmpc:GMPCConfig"),
        compiled=True,
        style=KindStyle("o", {(False, False): "#6baed6", (True, False): "#08519c"}),
    ),
    AgentKind(
        "mppi",
        "MPPI",
        "planner",
        _from_env("agents.mppi:MPPI"),
        functools.partial(_imported, "agents.mppi:MPPIConfig"),
        compiled=True,
        style=KindStyle("s", {(False, False): "#fd8d3c", (True, False): "#cb181d"}),
    ),
    # The NLP anchor (CasADi + IPOPT, the nlp extra; DECISIONS.md#ipopt-baseline): built once by CasADi.
    AgentKind(
        "ipopt",
        "IPOPT",
        "planner",
        _from_env("agents.nlp:NLPMPC"),
        functools.partial(_imported, "agents.nlp:NLPMPCConfig"),
        style=KindStyle("v", {(False, False): "#c9c23a", (True, False): "#48570f"}),
    ),
    AgentKind(
        "sac",
        "SAC",
        "policy",
        _make_policy,
        batched=False,
        shieldable=True,
        available=_policy_shipped,
        style=KindStyle(
            "^",
            {(False, False): "#c08bd6", (True, False): "#54278f", (False, True): "#f768a1", (True, True): "#ae017e"},
        ),
    ),
    AgentKind(
        "ppo",
        "PPO",
        "policy",
        _make_policy,
        batched=False,
        shieldable=True,
        available=_policy_shipped,
        style=KindStyle(
            "D",
            {(False, False): "#66c2a4", (True, False): "#01665e", (False, True): "#dfc27d", (True, True): "#8c510a"},
        ),
    ),
):
    register_agent_kind(_kind)
