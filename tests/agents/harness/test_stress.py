"""The stress suite: every (task, stress controller, start set) behind the default filter stays safe."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import safe_nav_envs
from agents.harness.episodes import evaluate
from agents.harness.experiments import experiment_for
from agents.harness.records import EpisodeRecord, episode_seed, load_records
from agents.harness.stress import (
    AGENT_METHODS,
    StressCase,
    agent_cases,
    controller_cases,
    replay,
    run_case,
    start_states,
    summarize_stress,
    table_markdown,
)
from agents.stress_agent import StressAgent, StressAgentConfig

torch.set_num_threads(1)  # small tensors: extra threads only contend on a shared machine

#: Episodes per case of the one-env suite (14 cases; the quadrotor's cost ~3x the unicycle's per episode): the
#: default tier's few, the slow tier's three times as many (and the vector path's 1,000 and 10,000 below).
EPISODES = {"unicycle": 10, "quadrotor": 5}
MORE_EPISODES = {"unicycle": 30, "quadrotor": 15}


def _strip(record: EpisodeRecord) -> dict[str, object]:
    return asdict(replace(record, agent_times=[], step_times=[], filter_times=[]))


def test_the_suite_enumerates_every_task_nominal_and_start_set() -> None:
    """Without ``tasks``, the comparison tasks (the suite's table); a task named, also one that is not one of them."""
    cases = controller_cases(5)
    for profile in safe_nav_envs.profiles():
        cls = profile.task_class
        mine = {(c.method, c.start_set) for c in cases if c.task == profile.short}
        expected = {(f"{n}-CBF", s) for n in cls.STRESS_CONTROLLERS for s in cls.START_SETS}
        assert mine == (expected if experiment_for(profile).comparison else set())
        named = {(c.method, c.start_set) for c in controller_cases(5, tasks=[profile.short])}
        assert named == expected
    assert {c.start_set for c in cases if c.task == "unicycle"} == {"env", "certified", "head_on"}
    assert {c.method for c in cases if c.task == "quadrotor"} == {
        "random-CBF",
        "adversarial-CBF",
        "hold_random-CBF",
        "hold_adversarial-CBF",
    }
    only = controller_cases(5, tasks=["SafeNav/Unicycle-v0"], controllers=["random"], start_sets=["head_on"])
    assert [c.label for c in only] == ["unicycle random-CBF head_on"]


@pytest.mark.parametrize(
    "episodes", [pytest.param(EPISODES, id="few"), pytest.param(MORE_EPISODES, id="more", marks=pytest.mark.slow)]
)
@pytest.mark.parametrize("case", controller_cases(1), ids=lambda c: c.slug)
def test_default_filter_keeps_every_nominal_safe_from_every_start_set(case: StressCase, episodes: dict) -> None:
    """The quality bar of issue 12 on a few episodes per case (the slow tests and the script run thousands)."""
    case = replace(case, episodes=episodes[case.task])
    summary, records = run_case(case)
    assert summary.unsafe_episodes == 0, f"unsafe episodes {summary.unsafe} of {case.label}"
    # Every visited state lies on a verified backup trajectory, so it keeps the backup's tightening.
    margin = gym.make(safe_nav_envs.get_profile(case.task).id).unwrapped.task.make_backup_spec().tightening
    assert summary.min_safety_margin >= margin - 1e-9
    assert summary.episodes == case.episodes and summary.barrier_form == "backup"
    assert summary.filtered_steps == summary.steps == sum(r.length for r in records)
    assert set(summary.fallback_steps) >= {"backup", "least_violation", "safe_action"}
    # The backup-set filter falls back to the backup action only, on every infeasible step and more.
    assert summary.fallback_steps["least_violation"] == summary.fallback_steps["safe_action"] == 0
    assert summary.fallback_steps["backup"] >= summary.infeasible_steps
    assert summary.mean_action_change > 0 and summary.filter_time_median_ms > 0
    assert summary.correction_mean == pytest.approx(summary.mean_action_change)  # every episode runs to its end
    assert summary.correction_max >= summary.correction_mean and 0 < summary.intervention_share <= 1


@pytest.mark.slow
@pytest.mark.parametrize("case", controller_cases(10_000), ids=lambda c: c.slug)
def test_default_filter_keeps_every_nominal_safe_over_10000_episodes(case: StressCase) -> None:
    """The issue's bar, through the vector path (about 1-2 min per quadrotor case on 2 cores)."""
    summary, _ = run_case(case, num_envs=1000)
    assert summary.unsafe_episodes == 0, f"unsafe episodes {summary.unsafe} of {case.label}"


def test_env_kwargs_reach_the_env_and_name_the_case() -> None:
    """A case's ``env_kwargs`` build its env (both paths), label it and reach its summary and table row."""
    case = StressCase("multirobot", "random-CBF", "certified", episodes=2, env_kwargs={"n_robots": 2})
    assert case.label == "multirobot random-CBF certified n_robots=2"
    assert case.slug == "multirobot_random_cbf_certified_n_robots=2"
    assert controller_cases(
        2, tasks=["multirobot"], controllers=["random"], start_sets=["certified"], env_kwargs={"n_robots": 2}
    ) == [case]
    for num_envs in (None, 2):
        summary, records = run_case(case, num_envs=num_envs)
        assert all(len(r.start) == 8 for r in records)  # two robots: nx = 8
        assert summary.env_kwargs == {"n_robots": 2} and summary.unsafe_episodes == 0
    assert "| multirobot n_robots=2 | random-CBF | backup | certified | 2 |" in table_markdown([summary])
    assert len(replay(case, 1).states[0]) == 8
    with pytest.raises(ValueError, match="barrier_form, not in env_kwargs"):
        StressCase("multirobot", "random-CBF", env_kwargs={"barrier_form": "pairwise"})
    with pytest.raises(ValueError, match="env_kwargs must be a mapping"):
        StressCase("multirobot", "random-CBF", env_kwargs=[("n_robots", 2)])  # type: ignore[arg-type]


def test_filter_overrides_reach_the_filter_and_name_the_case() -> None:
    """``filter_overrides`` build the case's filter (both paths), label it and reach its summary and table row;
    here without blends, so every fallback is the backup action itself."""
    case = StressCase("unicycle", "adversarial-CBF", "env", episodes=3, filter_overrides={"backup_blend": []})
    assert case.filter_overrides == {"backup_blend": ()}
    assert case.label == "unicycle adversarial-CBF env filter.backup_blend=()"
    with_blends = run_case(replace(case, filter_overrides={}))[0]
    for num_envs in (None, 3):
        summary, _ = run_case(case, num_envs=num_envs)
        assert summary.filter_overrides == {"backup_blend": ()} and summary.fallback_steps["blend"] == 0
        assert summary.fallback_steps["backup"] > 0 and summary.unsafe_episodes == 0
    assert with_blends.fallback_steps["blend"] > 0
    assert "| unicycle | adversarial-CBF | backup backup_blend=() | env | 3 |" in table_markdown([summary])
    with pytest.raises(ValueError, match=r"\['nope'\] are no SafetyFilterConfig fields"):
        StressCase("unicycle", "random-CBF", filter_overrides={"nope": 1})
    with pytest.raises(ValueError, match="need a filtered method"):
        StressCase("unicycle", "random", filter_overrides={"backup_blend": ()})
    with pytest.raises(ValueError, match="backup_blend must be"):
        StressCase("unicycle", "random-CBF", filter_overrides={"backup_blend": [2.0]})


@pytest.mark.parametrize("start_set", ["env", "certified"])
@pytest.mark.slow
def test_default_filter_keeps_four_swapping_robots_safe(start_set: str) -> None:
    """The multi-robot task (not in the comparison's cases): 100 episodes of random nominal inputs at N = 4."""
    case = StressCase("multirobot", "random-CBF", start_set, episodes=100, env_kwargs={"n_robots": 4})
    summary, _ = run_case(case, num_envs=100)
    assert summary.unsafe_episodes == 0, f"unsafe episodes {summary.unsafe} of {case.label}"
    assert summary.min_safety_margin >= gym.make("SafeNav/MultiRobot-v0").unwrapped.task.BACKUP_TIGHTENING - 1e-9
    assert summary.fallback_steps["least_violation"] == summary.fallback_steps["safe_action"] == 0
    assert summary.interventions > 0  # the filter acted: the random inputs do run into hazards


@pytest.mark.slow
@pytest.mark.parametrize("nominal", ["random", "adversarial"])
@pytest.mark.parametrize("start_set", ["env", "certified"])
def test_default_filter_keeps_eight_swapping_robots_safe(nominal: str, start_set: str) -> None:
    """Issue 15's case at N = 8, 200 episodes each (0 unsafe at 1,000 each: results/stress/multirobot_n8).

    The 1,000-episode bar is the committed result and its command; 1,000 episodes per case took
    over an hour of one core (the adversarial controller from the env's starts alone 48 min), so
    the tier CI runs repeats a fifth of it (DECISIONS.md#test-tiers).
    """
    case = StressCase("multirobot", f"{nominal}-CBF", start_set, episodes=200, env_kwargs={"n_robots": 8})
    summary, _ = run_case(case, num_envs=1000)
    assert summary.unsafe_episodes == 0, f"unsafe episodes {summary.unsafe} of {case.label}"
    assert summary.fallback_steps["least_violation"] == summary.fallback_steps["safe_action"] == 0


def test_env_start_set_is_the_envs_own_and_the_others_follow_the_seeding_rule() -> None:
    env = gym.make("SafeNav/Unicycle-v0")
    task = env.unwrapped.task
    assert start_states(task, "env", 0) is None
    starts = start_states(task, "head_on", 3)
    assert starts is not None
    np.testing.assert_array_equal(starts(2), task.sample_head_on_state(np.random.default_rng(episode_seed(3, 2))))
    # Through the sampler, "env" would give exactly the env's own reset (the same generator; the env wraps the angle).
    own = env.reset(seed=episode_seed(3, 2))[1]["state"]
    drawn = task.sample_initial_state(np.random.default_rng(episode_seed(3, 2)))
    np.testing.assert_array_equal(own, task.wrap_angles(torch.as_tensor(drawn)).numpy())
    with pytest.raises(ValueError, match="no start set 'nowhere'"):
        start_states(task, "nowhere", 0)


def test_a_case_is_deterministic_and_its_records_hold_the_start_set() -> None:
    case = StressCase("quadrotor", "random-CBF", "certified", episodes=4, seed=2)
    s1, r1 = run_case(case)
    s2, r2 = run_case(case)
    assert [_strip(r) for r in r1] == [_strip(r) for r in r2]
    untimed = ("filter_time_median_ms", "filter_time_p95_ms", "wall_time_s")
    assert replace(s1, **dict.fromkeys(untimed, 0.0)) == replace(s2, **dict.fromkeys(untimed, 0.0))
    task = gym.make("SafeNav/QuadrotorRoom-v0").unwrapped.task
    for i, r in enumerate(r1):
        assert r.seed == episode_seed(2, i)
        np.testing.assert_array_equal(r.start, task.sample_certified_state(np.random.default_rng(r.seed)))


def test_replay_repeats_the_episode_and_explains_the_records() -> None:
    case = StressCase("unicycle", "adversarial-CBF", "head_on", episodes=3, seed=1)
    _, records = run_case(case)
    for i, record in enumerate(records):
        trace = replay(case, i)
        assert trace.start == record.start and trace.safe == record.safe and trace.reset_seed == record.seed
        assert len(trace.states) == record.length + 1 == len(trace.safety_margin)
        assert len(trace.actions_nominal) == len(trace.actions_filtered) == len(trace.fallback) == record.length
        assert min(trace.safety_margin) == record.min_safety_margin
        counts: dict[str, int] = {}
        for kind in trace.fallback:
            if kind != "none":
                counts[kind] = counts.get(kind, 0) + 1
        assert counts == record.fallbacks
        change = np.linalg.norm(np.subtract(trace.actions_filtered, trace.actions_nominal), axis=-1).sum()
        assert change == pytest.approx(record.action_change, rel=1e-12)
        largest = np.linalg.norm(np.subtract(trace.actions_filtered, trace.actions_nominal), axis=-1).max()
        assert largest == pytest.approx(record.correction_max, rel=1e-12)
        # The nominal is the controller's own action: full turn at the obstacle, untouched by the filter.
        agent = StressAgent(gym.make("SafeNav/Unicycle-v0").unwrapped.task, StressAgentConfig("adversarial"))
        expected = [agent.act(np.asarray(s), None).tolist() for s in trace.states[:-1]]
        np.testing.assert_allclose(trace.actions_nominal, expected)
    with pytest.raises(ValueError, match="episode must lie"):
        replay(case, 3)


def test_unfiltered_reference_counts_unsafe_episodes() -> None:
    """Driving at the obstacle from the head-on line without the filter: every episode is unsafe, and listed."""
    case = StressCase("unicycle", "adversarial", "head_on", episodes=3)
    summary, _ = run_case(case)
    assert summary.unsafe_episodes == 3 and summary.unsafe == (0, 1, 2)
    assert summary.filtered_steps == 0 and math.isnan(summary.mean_action_change)
    assert math.isnan(summary.intervention_share) and math.isnan(summary.correction_max)
    assert math.isnan(summary.filter_time_median_ms)
    trace = replay(case, 1)
    assert not trace.safe and trace.fallback == ["none"] * len(trace.fallback)
    assert trace.actions_nominal == trace.actions_filtered
    table = table_markdown([summary])
    assert "| unicycle | adversarial | none | head_on | 3 | **3** |" in table


def test_another_barrier_form_cuts_the_starts_to_its_own_safe_set() -> None:
    """The paper's eq. 9 filter from its own head-on line: the known failure (``L_g`` vanishes head-on)."""
    case = StressCase("unicycle", "random-CBF", "head_on", episodes=10, barrier_form="paper")
    summary, records = run_case(case)
    assert summary.barrier_form == "paper"
    task = gym.make("SafeNav/Unicycle-v0", barrier_form="paper").unwrapped.task
    assert bool(task.in_barrier_safe_set(torch.as_tensor([r.start for r in records])).all())
    assert "| unicycle | random-CBF | paper | head_on | 10 |" in table_markdown([summary])


def test_policy_rows_run_on_the_env_starts_and_the_head_on_line() -> None:
    cases = agent_cases(2, methods=("SAC-CBF", "GMPC-CBF"), tasks=["unicycle"])
    assert [c.label for c in cases] == [
        "unicycle SAC-CBF env",
        "unicycle SAC-CBF head_on",
        "unicycle GMPC-CBF env",
        "unicycle GMPC-CBF head_on",
    ]
    assert {c.start_set for c in agent_cases(1, tasks=["quadrotor"])} == {"env"}  # no head-on line there
    assert all(m.endswith("-CBF") for m in AGENT_METHODS) and "GMPC-CBF" in AGENT_METHODS
    summary, _ = run_case(StressCase("unicycle", "SAC-CBF", "head_on", episodes=3))
    assert summary.unsafe_episodes == 0 and summary.filtered_steps == summary.steps


def test_bad_cases_are_refused() -> None:
    with pytest.raises(ValueError, match="no start set 'head_on'"):
        StressCase("quadrotor", "random-CBF", "head_on")
    with pytest.raises(ValueError, match="unknown method"):
        StressCase("unicycle", "nobody-CBF")
    with pytest.raises(ValueError, match="no barrier_form 'exact'"):
        StressCase("unicycle", "random-CBF", barrier_form="exact")
    with pytest.raises(ValueError, match="episodes"):
        StressCase("unicycle", "random-CBF", episodes=0)
    with pytest.raises(ValueError, match="at least one"):
        summarize_stress(StressCase("unicycle", "random-CBF"), [], "backup")


def test_the_summary_reports_the_intervention_share_and_the_corrections() -> None:
    """Four 10-step episodes, the filter changing 1, 2, 3, 4 steps by 0.5 each; the largest change 0.3 i."""
    records = [
        EpisodeRecord(
            episode=i, seed=i, cost=1.0, safe=True, goal_reached=False, min_safety_margin=0.1, length=10,
            terminated=False, agent_times=[0.0] * 10, filter_times=[1e-4] * 10, interventions=i + 1,
            action_change=0.5 * (i + 1), correction_max=0.3 * i,
        )
        for i in range(4)
    ]  # fmt: skip
    summary = summarize_stress(StressCase("unicycle", "random-CBF", episodes=4), records, "backup")
    assert summary.intervention_share == pytest.approx(0.25) and summary.interventions == 10
    assert summary.intervention_share_low < 0.25 < summary.intervention_share_high
    assert summary.correction_mean == pytest.approx(0.125) == summary.mean_action_change
    assert summary.correction_mean_low < 0.125 < summary.correction_mean_high
    assert summary.correction_max == pytest.approx(0.9)
    assert json.loads(json.dumps(summary.to_dict()))["intervention_share"] == pytest.approx(0.25)


def test_old_records_without_the_new_fields_still_load(tmp_path: Path) -> None:
    path = tmp_path / "old.jsonl"
    old = {
        "episode": 0,
        "seed": 1,
        "cost": 1.0,
        "safe": True,
        "goal_reached": False,
        "min_safety_margin": 0.1,
        "length": 3,
        "terminated": False,
        "agent_times": [0.0],
        "interventions": 1,
        "infeasible": 0,
    }
    path.write_text(json.dumps(old) + "\n")
    record = load_records(path)[0]
    assert record.fallbacks == {} and record.action_change == 0.0


def test_evaluate_with_initial_states_keeps_the_seeding_and_records_the_start(tmp_path: Path) -> None:
    env = gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False, max_episode_steps=5)
    task = env.unwrapped.task
    starts = [task.head_on_state(d) for d in (1.0, 0.8, 0.6)]
    agent = StressAgent(task, StressAgentConfig("random"))
    given = evaluate(agent, env, 3, seed=4, initial_states=lambda i: starts[i])
    assert [r.start for r in given.records] == [s.tolist() for s in starts]
    assert [r.seed for r in given.records] == [episode_seed(4, i) for i in range(3)]
    # Starts equal to the env's own give the env's own records.
    own = evaluate(agent, env, 3, seed=4)
    same = evaluate(
        agent,
        env,
        3,
        seed=4,
        initial_states=lambda i: task.sample_initial_state(np.random.default_rng(episode_seed(4, i))),
    )
    assert [_strip(r) for r in same.records] == [_strip(r) for r in own.records]
    # Resume checks the starts it was given.
    path = tmp_path / "run.jsonl"
    evaluate(agent, env, 2, seed=4, initial_states=lambda i: starts[i], jsonl_path=path)
    with pytest.raises(ValueError, match="started from"):
        evaluate(agent, env, 3, seed=4, initial_states=lambda i: starts[2 - i], jsonl_path=path)
    resumed = evaluate(agent, env, 3, seed=4, initial_states=lambda i: starts[i], jsonl_path=path)
    assert [_strip(r) for r in resumed.records] == [_strip(r) for r in given.records]


def test_batched_loop_takes_the_same_initial_states() -> None:
    from agents.harness.episodes import evaluate

    def make() -> gym.Env:
        return gym.make("SafeNav/QuadrotorRoom-v0", terminate_on_collision=False, max_episode_steps=6)

    task = make().unwrapped.task
    starts = start_states(task, "certified", 1)
    assert starts is not None
    seq = evaluate(StressAgent(task, StressAgentConfig("random")), make(), 4, seed=1, initial_states=starts)
    bat = evaluate(
        StressAgent(task, StressAgentConfig("random")), make, 4, seed=1, batch_size=3, initial_states=starts
    )
    assert [_strip(r) for r in bat.records] == [_strip(r) for r in seq.records]


@pytest.mark.parametrize("controller", ["random", "adversarial"])
def test_the_issue_head_on_starts_stay_safe(controller: str) -> None:
    """(-1, 0, 0), (-0.8, 0, 0), (-0.6, 0, 0), (-0.5, 0, 0), (-0.45, 0, 0): each certified, each episode safe."""
    from wrappers import CBFSafetyFilter

    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0", terminate_on_collision=False))
    task = env.unwrapped.task
    starts = [task.head_on_state(d) for d in (1.0, 0.8, 0.6, 0.5, 0.45)]
    assert bool(task.filter_certifies(torch.as_tensor(np.stack(starts))).all())
    agent = StressAgent(task, StressAgentConfig(controller))
    records = evaluate(agent, env, len(starts), seed=0, initial_states=lambda i: starts[i]).records
    assert all(r.safe for r in records), [r.min_safety_margin for r in records]
    assert min(r.min_safety_margin for r in records) >= task.BACKUP_TIGHTENING - 1e-9


@pytest.mark.parametrize(
    "case",
    [
        StressCase("quadrotor", "adversarial-CBF", "certified", episodes=5, seed=2),
        StressCase("unicycle", "random-CBF", "head_on", episodes=5, seed=1),
    ],
    ids=lambda c: c.slug,
)
def test_the_vector_path_gives_the_one_env_records(case: StressCase) -> None:
    """``num_envs``: gym.make_vec + VectorCBFSafetyFilter + evaluate, the same episodes (3 envs, padded)."""
    _, one = run_case(case)
    _, vec = run_case(case, num_envs=3)
    assert [_strip(r) for r in vec] == [_strip(r) for r in one]


@pytest.mark.slow  # the 10,000-episode cases cover it; the default tier keeps the per-start-set cases
@pytest.mark.parametrize("case", controller_cases(1000), ids=lambda c: c.slug)
def test_default_filter_keeps_every_nominal_safe_on_the_vector_path(case: StressCase) -> None:
    """Forward invariance on 1,000 episodes per case (300 for the quadrotor), every nominal and start set, batched."""
    if case.task == "quadrotor":
        case = replace(case, episodes=300)
    summary, _ = run_case(case, num_envs=case.episodes)
    assert summary.unsafe_episodes == 0, f"unsafe episodes {summary.unsafe} of {case.label}"
    assert summary.fallback_steps["least_violation"] == summary.fallback_steps["safe_action"] == 0


def test_scenario_cases_put_each_tasks_scenario_options_behind_the_robust_filter() -> None:
    from agents.harness.stress import SCENARIO_METHODS, scenario_cases

    cases = scenario_cases(10, scenarios=("mismatch", "nowhere"))
    assert {(c.task, c.method) for c in cases} == {(t, m) for t in ("unicycle", "quadrotor") for m in SCENARIO_METHODS}
    by_task = {c.task: c.env_kwargs for c in cases}
    assert by_task["quadrotor"] == experiment_for("quadrotor").scenarios["mismatch"].env_kwargs
    assert "model_mismatch" in cases[0].label
    assert scenario_cases(10, tasks=("multirobot",), scenarios=("mismatch",)) == []  # it has no such scenario
