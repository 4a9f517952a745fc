"""The evaluation loop on a hand-built point-mass task whose cost and safety are known exactly."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import TimeLimit

from agents import Agent
from agents.harness.episodes import RunOptions, evaluate, resolve_goal_radius
from agents.harness.records import EpisodeRecord, episode_seed
from agents.harness.summary import summarize
from safe_nav_envs import SafeNavEnv, TaskModel
from wrappers.cbf.barrier import Barrier

DT = 0.1


class _PointTask(TaskModel):
    """``p_dot = u`` in the plane, goal (1, 0), a wall at ``x = wall``: ``l = wall - px``."""

    nx, nu = 2, 2
    state_names = ("x", "y")
    constraint_names = ("wall",)

    def __init__(self, wall: float) -> None:
        super().__init__(DT, (-1.0, -1.0), (1.0, 1.0), (1.0, 0.0))
        self.wall = wall

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)

    def constraints(self, x: torch.Tensor) -> torch.Tensor:
        return (self.wall - x[..., 0]).unsqueeze(-1)

    def barriers(self) -> list[Barrier]:
        return [Barrier(lambda x: self.wall - x[..., 0], 1, 1.0)]

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([-1.0, rng.uniform(-0.001, 0.001)])

    def set_goal(self, goal: Any) -> None:  # pragma: no cover - not used
        raise NotImplementedError


class _PointEnv(SafeNavEnv):
    def __init__(self, wall: float) -> None:
        super().__init__(_PointTask(wall), np.array([5.0, 5.0]), False, 0.0, None)

    def draw_scene(self, ax: Any, trajectory: np.ndarray) -> None:  # pragma: no cover - not rendered
        ax.plot(trajectory[:, 0], trajectory[:, 1])


class _Constant:
    """Moves right at full speed; remembers its reset seeds and observations."""

    def __init__(self, action: tuple[float, ...] = (1.0, 0.0)) -> None:
        self.action = np.array(action, dtype=np.float32)
        self.seeds: list[int | None] = []
        self.starts: list[np.ndarray] = []

    def reset(self, seed: int | None = None) -> None:
        self.seeds.append(seed)
        self._fresh = True

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        if self._fresh:
            self.starts.append(np.asarray(obs).copy())
            self._fresh = False
        return self.action


def _env(wall: float) -> gym.Env:
    return TimeLimit(_PointEnv(wall), max_episode_steps=10)


#: ``_PointEnv`` has no registered task profile, so its runs name their goal radius.
GOAL = 0.1


def _strip_times(record: EpisodeRecord) -> dict[str, Any]:
    return asdict(replace(record, agent_times=[], step_times=[], filter_times=[]))


@pytest.mark.parametrize("name", ["GMPC-CBF", "MPPI", "SAC-CBF", "random-CBF", "adversarial"])
def test_every_agent_kind_keeps_the_protocol_contract(name: str) -> None:
    """Not just the method names (``isinstance`` of a runtime-checkable Protocol checks only those): every kind
    of agent returns float ``(nu,)`` actions inside the env's box, and a reset with the same seed repeats the
    episode exactly."""
    from agents.harness.comparison import build, parse_method

    agent, env = build(parse_method(name), "unicycle", agent_overrides=_SMALL.get(name.split("-")[0]))
    assert isinstance(agent, Agent)
    space = env.action_space
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=3)
        agent.reset(seed=3)
        actions = []
        for _ in range(5):
            u = np.asarray(agent.act(obs, info))
            assert u.shape == space.shape and np.issubdtype(u.dtype, np.floating)
            assert space.contains(u.astype(space.dtype))
            actions.append(u)
            obs, _, _, _, info = env.step(u)
        runs.append(np.stack(actions))
    assert np.array_equal(runs[0], runs[1])
    env.close()


#: Small budgets for the eager planners in the protocol test.
_SMALL: dict[str, dict[str, Any]] = {"GMPC": {"max_iterations": 3}, "MPPI": {"samples": 16}}


@pytest.mark.parametrize(("wall", "safe", "margin"), [(0.5, True, 0.5), (-0.45, False, -0.45)])
def test_metrics_known_exactly(wall: float, safe: bool, margin: float) -> None:
    result = evaluate(_Constant(), _env(wall), n_episodes=3, seed=7, goal_radius=1.05, record_trajectory=True)
    for r in result.records:
        # x_k = -1 + 0.1 k for k = 0..9 while running; distance to the goal 2 - 0.1 k (y is ~0).
        assert r.cost == pytest.approx(sum((2 - 0.1 * k) * DT for k in range(10)), abs=1e-5)
        assert r.length == 10 and not r.terminated
        assert r.safe is safe
        assert r.min_safety_margin == pytest.approx(margin, abs=1e-9)
        assert r.goal_reached  # the final distance is 1.0 <= 1.05
        assert len(r.trajectory) == 11 and len(r.agent_times) == 10
    s = result.summary
    assert s.n_episodes == 3 and s.safety_rate == (100.0 if safe else 0.0)
    assert s.cost_all == pytest.approx(1.55, abs=1e-5)
    assert (s.cost_safe == pytest.approx(1.55, abs=1e-5)) if safe else np.isnan(s.cost_safe)
    assert np.isnan(s.filter_time_median) and s.interventions == 0


def test_goal_not_reached_with_small_radius() -> None:
    result = evaluate(_Constant(), _env(0.5), n_episodes=1, goal_radius=0.5)
    assert not result.records[0].goal_reached


def test_identical_starts_across_agents_and_seeded_resets() -> None:
    a, b = _Constant(), _Constant((0.0,))
    evaluate(a, _env(0.5), n_episodes=4, seed=3, goal_radius=GOAL)
    evaluate(b, gym.make("SafeNav/Unicycle-v0"), n_episodes=4, seed=3)  # a different agent and env
    assert a.seeds == b.seeds == [episode_seed(3, i) for i in range(4)]
    c = _Constant()
    evaluate(c, _env(0.5), n_episodes=4, seed=3, goal_radius=GOAL)
    assert all(np.array_equal(x, y) for x, y in zip(a.starts, c.starts, strict=True))
    assert len({float(s[1]) for s in a.starts}) == 4  # different episodes, different starts


def test_unicycle_run_is_deterministic() -> None:
    env = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False)
    r1 = evaluate(_Constant((0.0,)), env, n_episodes=5, seed=11, record_trajectory=True)
    r2 = evaluate(_Constant((0.0,)), env, n_episodes=5, seed=11, record_trajectory=True)
    assert [_strip_times(r) for r in r1.records] == [_strip_times(r) for r in r2.records]
    assert 0 <= r1.summary.safety_rate < 100  # driving straight hits the obstacle on some starts


def test_resume_loses_nothing_and_duplicates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "run.jsonl"
    full = evaluate(_Constant(), _env(0.5), n_episodes=6, seed=5, goal_radius=GOAL)
    evaluate(_Constant(), _env(0.5), n_episodes=3, seed=5, jsonl_path=path, goal_radius=GOAL)  # "interrupted" after 3
    with path.open("a") as fh:
        fh.write('{"episode": 3, "seed": 1, "co')  # a torn write from the interruption
    agent = _Constant()
    resumed = evaluate(agent, _env(0.5), n_episodes=6, seed=5, jsonl_path=path, goal_radius=GOAL)
    assert agent.seeds == [episode_seed(5, i) for i in (3, 4, 5)]  # only the missing episodes ran
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [line["episode"] for line in lines] == list(range(6))
    assert [_strip_times(r) for r in resumed.records] == [_strip_times(r) for r in full.records]
    again = _Constant()
    evaluate(again, _env(0.5), n_episodes=6, seed=5, jsonl_path=path, goal_radius=GOAL)
    assert again.seeds == []  # nothing left to run


def test_resume_keeps_episodes_past_the_requested_count(tmp_path: Path) -> None:
    """A shorter rerun on the same file reads what it needs and deletes nothing."""
    path = tmp_path / "run.jsonl"
    evaluate(_Constant(), _env(0.5), n_episodes=6, seed=5, jsonl_path=path, goal_radius=GOAL)
    agent = _Constant()
    short = evaluate(agent, _env(0.5), n_episodes=3, seed=5, jsonl_path=path, goal_radius=GOAL)
    assert agent.seeds == [] and len(short.records) == 3
    assert [json.loads(line)["episode"] for line in path.read_text().splitlines()] == list(range(6))


class _Configured(_Constant):
    def __init__(self, gain: float) -> None:
        super().__init__()
        self.config = {"gain": gain}


def test_resume_refuses_records_of_another_run(tmp_path: Path) -> None:
    """Another seed, agent config, env or start distribution: a clear error instead of stale records."""
    path = tmp_path / "run.jsonl"
    evaluate(_Configured(1.0), _env(0.5), n_episodes=3, seed=5, jsonl_path=path, goal_radius=GOAL)
    with pytest.raises(ValueError, match="reset seed"):
        evaluate(_Configured(1.0), _env(0.5), n_episodes=3, seed=6, jsonl_path=path, goal_radius=GOAL)
    with pytest.raises(ValueError, match=r"another run.*agent.*gain"):
        evaluate(_Configured(2.0), _env(0.5), n_episodes=3, seed=5, jsonl_path=path, goal_radius=GOAL)
    with pytest.raises(ValueError, match=r"another run.*env"):
        evaluate(
            _Configured(1.0),
            gym.wrappers.ClipAction(_env(0.5)),
            n_episodes=3,
            seed=5,
            jsonl_path=path,
            goal_radius=GOAL,
        )
    moved = _env(0.5)
    moved.unwrapped.task.sample_initial_state = lambda rng: np.array([-0.9, rng.uniform(-0.001, 0.001)])
    with pytest.raises(ValueError, match="start distribution changed"):
        evaluate(_Configured(1.0), moved, n_episodes=3, seed=5, jsonl_path=path, goal_radius=GOAL)
    agent = _Configured(1.0)
    evaluate(agent, _env(0.5), n_episodes=4, seed=5, jsonl_path=path, goal_radius=GOAL)  # the same run resumes
    assert agent.seeds == [episode_seed(5, 3)]


def test_resume_refuses_other_env_arguments(tmp_path: Path) -> None:
    """``gym.make`` arguments that leave the starts alone (the filter gains) are caught by the sidecar."""
    import safe_nav_envs  # noqa: F401

    path = tmp_path / "run.jsonl"
    make = lambda **kw: gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, **kw)  # noqa: E731
    evaluate(_Constant((0.0,)), make(), n_episodes=1, seed=0, jsonl_path=path)
    with pytest.raises(ValueError, match="barrier_alpha"):
        evaluate(_Constant((0.0,)), make(barrier_alpha=4.0), n_episodes=1, seed=0, jsonl_path=path)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(_Constant(), _env(0.5), n_episodes=0, goal_radius=GOAL)
    with pytest.raises(ValueError, match="goal_radius"):
        evaluate(_Constant(), _env(0.5), n_episodes=1, goal_radius=-1.0)
    with pytest.raises(ValueError, match="task"):
        evaluate(_Constant(), gym.make("CartPole-v1"), n_episodes=1)
    with pytest.raises(ValueError, match="at least one"):
        summarize([])


class _ConstantPlanner:
    """A batch planner: full speed right for every state."""

    def reset(self, seed: int | None = None) -> None:
        pass

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0]], dtype=x.dtype).expand(x.shape[0], 2)


def test_batched_equals_sequential_on_known_task(tmp_path: Path) -> None:
    seq = evaluate(_Constant(), _env(-0.45), n_episodes=7, seed=2, goal_radius=GOAL)
    bat = evaluate(_ConstantPlanner(), lambda: _env(-0.45), n_episodes=7, seed=2, batch_size=3, goal_radius=GOAL)
    assert [_strip_times(r) for r in bat.records] == [_strip_times(r) for r in seq.records]
    path = tmp_path / "b.jsonl"
    evaluate(
        _ConstantPlanner(), lambda: _env(-0.45), n_episodes=4, seed=2, batch_size=3, jsonl_path=path, goal_radius=GOAL
    )
    resumed = evaluate(
        _ConstantPlanner(), lambda: _env(-0.45), 7, seed=2, batch_size=3, jsonl_path=path, goal_radius=GOAL
    )
    assert [_strip_times(r) for r in resumed.records] == [_strip_times(r) for r in seq.records]
    assert [json.loads(line)["episode"] for line in path.read_text().splitlines()] == list(range(7))
    with pytest.raises(ValueError, match="batch_size"):
        evaluate(_ConstantPlanner(), lambda: _env(0.5), 1, batch_size=0, goal_radius=GOAL)


@pytest.mark.slow
def test_batched_gmpc_equals_sequential() -> None:
    from agents.gmpc import GMPC, GMPCConfig

    def make() -> gym.Env:
        return gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False)

    config = GMPCConfig(max_iterations=5)
    seq = evaluate(GMPC.from_env(make(), config), make(), n_episodes=3, seed=4, goal_radius=GOAL)
    bat = evaluate(GMPC.from_env(make(), config), make, n_episodes=3, seed=4, batch_size=3, goal_radius=GOAL)
    for a, b in zip(seq.records, bat.records, strict=True):
        assert a.safe == b.safe and a.length == b.length
        assert a.cost == pytest.approx(b.cost, rel=1e-9)


def test_goal_radius_comes_from_the_task_profile() -> None:
    import safe_nav_envs

    env = gym.make("SafeNav/Unicycle-v0")
    assert resolve_goal_radius(env, None) == safe_nav_envs.get_profile("unicycle").goal_radius
    assert resolve_goal_radius(env, 0.3) == 0.3
    with pytest.raises(ValueError, match="no registered task profile"):
        evaluate(_Constant(), _env(0.5), n_episodes=1)


@pytest.mark.parametrize("batch_size", [1, 2, 3])
def test_batched_mppi_records_do_not_depend_on_the_batch_size(batch_size: int) -> None:
    """Each episode draws its noise from its own generator: batched records equal the sequential ones."""
    from agents.mppi import MPPI, MPPIConfig

    def make() -> gym.Env:
        return gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, max_episode_steps=8)

    config = MPPIConfig(samples=32)
    seq = evaluate(MPPI.from_env(make(), config), make(), n_episodes=3, seed=4)
    bat = evaluate(MPPI.from_env(make(), config), make, n_episodes=3, seed=4, batch_size=batch_size)
    for a, b in zip(seq.records, bat.records, strict=True):
        assert a.start == b.start and a.safe == b.safe and a.length == b.length
        assert a.cost == pytest.approx(b.cost, rel=1e-12)
    # A different run seed draws different noise (the test above is not vacuous).
    other = evaluate(MPPI.from_env(make(), config), make(), n_episodes=1, seed=5)
    assert other.records[0].cost != seq.records[0].cost


def test_batched_nominal_agent_equals_sequential() -> None:
    from agents.stress_agent import StressAgent, StressAgentConfig

    def make() -> gym.Env:
        return gym.make("SafeNav/QuadrotorRoom-v0", terminate_on_collision=False, max_episode_steps=10)

    seq = evaluate(StressAgent.from_env(make(), StressAgentConfig("random")), make(), n_episodes=4, seed=1)
    bat = evaluate(StressAgent.from_env(make(), StressAgentConfig("random")), make, 4, seed=1, batch_size=3)
    assert [_strip_times(r) for r in bat.records] == [_strip_times(r) for r in seq.records]


def test_records_keep_the_true_state_when_the_env_reports_a_noisy_one(tmp_path: Path) -> None:
    from agents.stress_agent import StressAgent, StressAgentConfig

    env = gym.make("SafeNav/Unicycle-v0", perturbations={"observation_noise": 0.05}, terminate_on_collision=False)
    agent = StressAgent.from_env(env, StressAgentConfig("random"))
    path = tmp_path / "noisy.jsonl"
    record = evaluate(agent, env, 1, 0, record_trajectory=True, jsonl_path=path).records[0]
    _, info = env.reset(seed=episode_seed(0, 0))
    assert record.start == list(info["true_state"]) and not np.allclose(info["state"], info["true_state"])
    traj = np.asarray(record.trajectory)
    margins = env.unwrapped.task.safety(torch.as_tensor(traj)).numpy()  # type: ignore[attr-defined]
    assert record.min_safety_margin == pytest.approx(float(margins.min()))  # the true states' margins
    # A resume checks the true start too: the finished episode is read back, not rerun.
    again = evaluate(agent, env, 1, 0, record_trajectory=True, jsonl_path=path).records[0]
    assert again == record
    env.close()


def test_one_options_object_and_its_keywords_are_the_same_run() -> None:
    """``RunOptions`` and its fields as keywords give the same records; a keyword replaces the object's field."""
    options = RunOptions(goal_radius=GOAL, record_trajectory=True)
    by_object = evaluate(_Constant(), _env(-0.45), 3, seed=2, options=options)
    by_keywords = evaluate(_Constant(), _env(-0.45), 3, seed=2, goal_radius=GOAL, record_trajectory=True)
    assert [_strip_times(r) for r in by_object.records] == [_strip_times(r) for r in by_keywords.records]
    assert all(r.trajectory is not None for r in by_object.records)
    replaced = evaluate(_Constant(), _env(-0.45), 3, seed=2, options=options, record_trajectory=False)
    assert all(r.trajectory is None for r in replaced.records)


def test_bad_options_are_named() -> None:
    with pytest.raises(TypeError, match="goal_radiu"):
        evaluate(_Constant(), _env(0.5), 1, goal_radiu=0.1)
    with pytest.raises(TypeError, match=r"_Constant.*plan"):
        evaluate(_Constant(), lambda: _env(0.5), 1, goal_radius=GOAL)  # type: ignore[arg-type]


def test_the_loops_before_the_one_loop_are_deprecated_aliases() -> None:
    from agents.harness.episodes import evaluate_batched

    seq = evaluate(_Constant(), _env(-0.45), n_episodes=2, seed=2, goal_radius=GOAL)
    with pytest.warns(DeprecationWarning, match="evaluate_batched"):
        bat = evaluate_batched(_ConstantPlanner(), lambda: _env(-0.45), 2, seed=2, batch_size=2, goal_radius=GOAL)
    assert [_strip_times(r) for r in bat.records] == [_strip_times(r) for r in seq.records]


class _ActionLog(gym.Wrapper):
    """Keeps every action the env is stepped with (innermost, as the plant sees it)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []

    def step(self, action: Any) -> Any:
        self.actions.append(np.array(action, copy=True))
        return self.env.step(action)


class _Float64Planner:
    """A float64 input float32 cannot represent, for every state: an agent and a batch planner."""

    def __init__(self, action: tuple[float, ...]) -> None:
        self.action = np.array(action, dtype=np.float64)

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        pass

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        return self.action.copy()

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.action).expand(x.shape[0], self.action.size).clone()


@pytest.mark.parametrize("batch_size", [None, 2])
def test_the_env_is_stepped_in_its_action_dtype(batch_size: int | None) -> None:
    """A float64 plan reaches the env as its action space's float32, sequential or batched."""
    logs: list[_ActionLog] = []

    def make() -> gym.Env:
        logs.append(_ActionLog(_PointEnv(-0.45)))
        return TimeLimit(logs[-1], max_episode_steps=4)

    agent = _Float64Planner((1 / 3, -1 / 7))
    if batch_size is None:
        evaluate(agent, make(), n_episodes=2, seed=1, goal_radius=GOAL)
    else:
        evaluate(agent, make, n_episodes=2, seed=1, batch_size=batch_size, goal_radius=GOAL)
    stepped = [a for log in logs for a in log.actions]
    assert stepped and all(a.dtype == np.float32 for a in stepped)
    assert all(np.array_equal(a, agent.action.astype(np.float32)) for a in stepped)


def test_filtered_and_unfiltered_runs_agree_where_the_filter_leaves_the_nominal() -> None:
    """The same float64 agent with and without the filter: the same inputs, so the same records.

    Before the loop cast every input to the action dtype, the filter's float32 output parted
    the pair at the first step (DECISIONS#action-dtype).
    """
    from wrappers import CBFSafetyFilter

    def make() -> gym.Env:
        return gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, max_episode_steps=8)

    agent = _Float64Planner((-4 / 3,))  # a right turn: far from the obstacle, the filter never acts
    plain = evaluate(agent, make(), n_episodes=3, seed=0, record_trajectory=True)
    filtered = evaluate(agent, CBFSafetyFilter(make()), n_episodes=3, seed=0, record_trajectory=True)
    for a, b in zip(plain.records, filtered.records, strict=True):
        assert b.interventions == 0 and b.action_change == 0.0
        assert a.trajectory == b.trajectory and a.cost == b.cost


def test_in_action_dtype_known_answers() -> None:
    """A ``Box`` casts to its dtype (float32 or float64, lists too); other spaces pass the action through."""
    from agents.harness.episodes import in_action_dtype

    f32 = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    f64 = gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
    got = in_action_dtype(f32, [1 / 3, -1.0])
    assert got.dtype == np.float32 and np.array_equal(got, np.array([1 / 3, -1.0], np.float32))
    x = np.array([1 / 3, 0.25])
    assert in_action_dtype(f64, x).dtype == np.float64 and np.array_equal(in_action_dtype(f64, x), x)
    assert in_action_dtype(gym.spaces.Discrete(3), 2) == 2
    ints = gym.spaces.Box(0, 5, (1,), np.int64)
    assert np.array_equal(in_action_dtype(ints, np.array([2.7])), [2.7])  # not truncated to 2
    huge = np.array([1e39, 0.5])  # finite, beyond float32: kept for the env to clip, never inf
    assert in_action_dtype(f32, huge) is huge
    nan = np.array([np.nan, 0.5])
    assert np.isnan(in_action_dtype(f32, nan)[0])  # non-finite stays non-finite: the env names it
    # What is not a real number is passed as it is, for the env's own check to name.
    for bad in (None, [True], [1 + 2j], ["a"], "1", {"u": 1.0}, [1.0, [2.0]]):
        assert in_action_dtype(f32, bad) is bad


class _Returns:
    """An agent whose every action is ``action``."""

    def __init__(self, action: Any) -> None:
        self.action = action

    def reset(self, seed: int | None = None) -> None:
        pass

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> Any:
        return self.action


@pytest.mark.parametrize(
    ("action", "match"),
    [
        (None, r"action must be real.*got None"),
        ([True], r"action must be real.*booleans"),
        ([1 + 2j], r"action must be real.*complex"),
        (["a"], r"action must be real.*strings"),
        ([float("nan")], r"finite|NaN"),
    ],
)
def test_a_bad_action_is_named_by_the_env_through_the_loop(action: Any, match: str) -> None:
    """The loop's cast never turns a bad action into a number: the env's own error reaches the caller."""
    env = gym.make("SafeNav/Unicycle-v0", max_episode_steps=3)
    with pytest.raises(ValueError, match=match):
        evaluate(_Returns(action), env, n_episodes=1, seed=0)


def _observed(run: Any) -> dict[int, list[Any]]:
    """Run ``run(observer)`` and return what the observer saw: per episode, each info's ``state``."""
    seen: dict[int, list[Any]] = {}

    def observe(episode: int, info: Any, action: Any) -> None:
        assert (action is None) == (episode not in seen)  # the reset's info first, without an input
        seen.setdefault(episode, []).append(np.asarray(info["state"], dtype=np.float64))

    run(observe)
    return seen


class _Turning:
    """A batch planner for the unicycle: a constant turn rate for every state."""

    def reset(self, seed: int | Sequence[int] | None = None) -> None:
        pass

    def plan(self, x: torch.Tensor) -> torch.Tensor:
        return torch.full((x.shape[0], 1), 0.5, dtype=x.dtype)


def test_the_observer_sees_every_state_of_every_episode_in_order_on_every_path() -> None:
    def check(seen: dict[int, list[Any]], records: Sequence[EpisodeRecord]) -> None:
        assert sorted(seen) == [r.episode for r in records]
        for r in records:
            assert r.trajectory is not None and len(seen[r.episode]) == r.length + 1
            np.testing.assert_allclose(np.stack(seen[r.episode]), np.asarray(r.trajectory), rtol=0, atol=1e-6)

    out: dict[str, Any] = {}
    common = {"n_episodes": 5, "seed": 2, "goal_radius": GOAL, "record_trajectory": True}
    seq = _observed(lambda o: out.update(seq=evaluate(_Constant(), _env(-0.45), observer=o, **common)))
    check(seq, out["seq"].records)
    bat = _observed(
        lambda o: out.update(bat=evaluate(_ConstantPlanner(), lambda: _env(-0.45), batch_size=3, observer=o, **common))
    )
    check(bat, out["bat"].records)
    vec_env = gym.make_vec("SafeNav/Unicycle-v0", num_envs=2, terminate_on_collision=False)
    turn = _Turning()
    vec = _observed(lambda o: out.update(vec=evaluate(turn, vec_env, observer=o, **{**common, "n_episodes": 3})))
    check(vec, out["vec"].records)
