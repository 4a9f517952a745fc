"""The stress suite's user systems: Gymnasium's Pendulum-v1 with an angle limit, filtered as a user would."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents.harness.user_systems import ANGLE_LIMIT, USER_SYSTEMS, UserCase, pendulum_backup, run_user_case
from wrappers import CBFSafetyFilter


def test_the_pendulum_step_is_the_envs_own() -> None:
    """The torch step of the example is Pendulum-v1.step, from random states and torques (beyond the clip too).

    Not to the last bit: the env multiplies its float32 action in float32 (NumPy 2 promotion), the model in
    float64, 2e-8 rad/s apart at most; the backup's margin (1 mrad) absorbs it (DECISIONS.md#plant-step).
    """
    env = gym.make("Pendulum-v1")
    spec, _ = pendulum_backup(env, "step")
    assert spec.model is not None
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    for _ in range(200):
        x = np.array([rng.uniform(-np.pi, np.pi), rng.uniform(-8, 8)])
        u = np.array([rng.uniform(-3, 3)])  # beyond the torque limit too: the env clips it, so does the model
        env.unwrapped.state = x.copy()  # type: ignore[attr-defined]
        env.step(u.astype(np.float32))
        with torch.no_grad():
            ours = spec.model.step(
                torch.as_tensor(x)[None], torch.as_tensor(u.astype(np.float32), dtype=torch.float64)[None]
            )
        np.testing.assert_allclose(ours[0].numpy(), env.unwrapped.state, rtol=0, atol=5e-8)  # type: ignore[attr-defined]


@pytest.mark.parametrize("variant", ["step", "discrete", "integrator"])
@pytest.mark.parametrize("nominal", ["random", "adversarial"])
def test_the_plant_guarantee_holds_on_an_env_we_do_not_own(variant: str, nominal: str) -> None:
    summary = run_user_case(UserCase("pendulum", variant, nominal, episodes=4))
    assert summary.unsafe_episodes == 0 and summary.min_safety_margin > 0
    assert summary.fallback_steps["safe_action"] == 0 and summary.steps == 4 * 200


def test_the_euler_model_alone_lets_the_pendulum_fall() -> None:
    """The reference: the recipe that holds only on an Euler plant (the issue's 37 of 40)."""
    summary = run_user_case(UserCase("pendulum", "euler", "adversarial", episodes=4))
    assert summary.unsafe_episodes >= 2 and summary.min_safety_margin < -1.0


def test_the_same_wrong_model_behind_the_blends_differs_only_in_its_fallbacks() -> None:
    """``euler_blend``: the Euler model with the default blends (the side effect of DECISIONS.md#backup-blend,
    0 of 40 unsafe there against 37): the same spec; here its uncertified steps get blends, the reference none."""
    blend = run_user_case(UserCase("pendulum", "euler_blend", "adversarial", episodes=4))
    whole = run_user_case(UserCase("pendulum", "euler", "adversarial", episodes=4))
    assert blend.fallback_steps["blend"] > 0 and whole.fallback_steps["blend"] == 0
    assert blend.unsafe_episodes < whole.unsafe_episodes


def test_with_a_binding_limit_the_plant_runs_to_the_certified_edge_and_no_further() -> None:
    summary = run_user_case(UserCase("pendulum_tight", "step", "adversarial", episodes=2))
    assert summary.unsafe_episodes == 0
    assert 0 < summary.min_safety_margin < 2e-3  # the backup's 1 mrad margin, reached


def test_user_cases_are_deterministic() -> None:
    a = run_user_case(UserCase("pendulum", "step", "random", episodes=2, seed=3))
    b = run_user_case(UserCase("pendulum", "step", "random", episodes=2, seed=3))
    assert (a.interventions, a.fallback_steps, a.min_safety_margin) == (
        b.interventions,
        b.fallback_steps,
        b.min_safety_margin,
    )


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"system": "cartpole"}, "unknown user system 'cartpole'"),
        ({"variant": "rk9"}, "no variant 'rk9'"),
        ({"nominal": "polite"}, "no stress controller 'polite'"),
        ({"episodes": 0}, "episodes"),
    ],
)
def test_bad_user_cases_are_refused_by_name(kwargs: dict, match: str) -> None:
    fields = {"system": "pendulum", "variant": "step", "nominal": "random", **kwargs}
    with pytest.raises(ValueError, match=match):
        UserCase(**fields)


def test_every_user_system_names_its_variants_and_limit() -> None:
    assert USER_SYSTEMS["pendulum"].safety_margin(np.array([ANGLE_LIMIT, 0.0])) == 0.0
    assert USER_SYSTEMS["pendulum_tight"].safety_margin(np.array([0.0, 5.0])) == pytest.approx(0.3)
    for system in USER_SYSTEMS.values():
        assert system.variants[-1] == "euler"


def test_the_vector_filter_takes_the_single_filters_decisions_on_the_pendulum() -> None:
    """VectorCBFSafetyFilter on a SyncVectorEnv of Pendulum-v1 with the plant-step spec: every env's applied action
    and fallback equal a CBFSafetyFilter's on the same env (the batched path of the plant-step model)."""
    from wrappers import VectorCBFSafetyFilter

    n, rng = 3, np.random.default_rng(7)
    venv = gym.make_vec("Pendulum-v1", num_envs=n, vectorization_mode="sync")
    spec, _ = pendulum_backup(venv.envs[0], "step")  # type: ignore[attr-defined]
    states = lambda obs, info: np.stack([np.asarray(e.unwrapped.state, dtype=np.float64) for e in venv.envs])  # noqa: E731
    vector = VectorCBFSafetyFilter(venv, backup_set=spec, state_dim=2, state_fn=states)
    singles = [gym.make("Pendulum-v1") for _ in range(n)]
    wrapped = [
        CBFSafetyFilter(e, backup_set=spec, state_dim=2, state_fn=lambda o, i, e=e: np.array(e.unwrapped.state))
        for e in singles
    ]
    options = {"x_init": 0.15, "y_init": 0.15}
    vector.reset(seed=11, options=options)
    for i, w in enumerate(wrapped):
        w.reset(seed=11 + i, options=options)
    for _ in range(40):
        actions = rng.uniform(-2, 2, (n, 1))
        _, _, _, _, vinfo = vector.step(actions)
        for i, w in enumerate(wrapped):
            _, _, _, _, info = w.step(actions[i])
            np.testing.assert_allclose(vinfo["action_filtered"][i], info["action_filtered"], atol=1e-6)
            assert vinfo["cbf_fallback"][i] == info["cbf_fallback"]


@pytest.mark.parametrize("plant", [{"m": 1.2, "l": 1.2}, {"m": 1.13, "l": 1.17}])
def test_a_parameter_box_holds_where_the_nominal_model_fails(plant: dict) -> None:
    """The true pendulum's mass and length inside the +-20 % box: the box variant holds, the nominal model falls.

    (At ``m x 1.2, l x 0.8`` the nominal model behind the default backup blends happens to hold, 20 of 20
    episodes: a side effect of the smaller corrections, not a guarantee; DECISIONS.md#backup-blend.)"""
    box = run_user_case(UserCase("pendulum", "box", "adversarial", episodes=3, plant=plant))
    nominal = run_user_case(UserCase("pendulum", "step", "adversarial", episodes=3, plant=plant))
    assert box.unsafe_episodes == 0 and box.min_safety_margin > 0
    assert nominal.unsafe_episodes >= 2
    assert box.env_kwargs == {"plant": plant}


def test_a_plant_attribute_the_env_lacks_is_named() -> None:
    with pytest.raises(ValueError, match="no attribute 'mass'"):
        run_user_case(UserCase("pendulum", "step", "random", episodes=1, plant={"mass": 1.1}))
    with pytest.raises(ValueError, match=r"plant\['m'\] must be a factor"):
        UserCase("pendulum", "step", "random", plant={"m": 0.0})
