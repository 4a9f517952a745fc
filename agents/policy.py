"""RL policies behind the :class:`~agents.Agent` protocol, and the shipped trained policies.

:class:`PolicyAgent` wraps any stable-baselines3 model or policy (or any object
with SB3's ``predict(obs, deterministic=...)``) trained on the shaped,
normalised env of ``scripts/train_rl.py``. It applies the same transforms
itself, so it takes the env's **raw** observation and returns an action in
the env's **own** box: it drops into the evaluation loop like a planner, with
or without the CBF filter around the env::

    import gymnasium as gym
    import safe_nav_envs
    from agents import load_policy
    from agents.harness.episodes import evaluate
    from wrappers import CBFSafetyFilter

    env = CBFSafetyFilter(gym.make("SafeNav/Unicycle-v0"))
    agent = load_policy("sac", "SafeNav/Unicycle-v0", env=env)
    print(evaluate(agent, env, n_episodes=100).summary)

Shipped policies live in ``agents/policies/`` with a ``manifest.json``
(algorithm, task, timesteps, seed, shielded training or not, training wall
time, evaluation scores and the command that reproduces each file);
:func:`list_policies` reads it, :func:`load_policy` loads one.

**Security**: a policy file is a pickle (``torch.load(..., weights_only=False)``,
needed because SB3 stores the policy's constructor arguments, gymnasium spaces
included). Unpickling runs arbitrary code: load only files you trust, such as
the ones shipped with this package or produced by your own training runs.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from wrappers.rl import ObservationShaping, denormalize_action

__all__ = [
    "PolicyAgent",
    "PolicyFileError",
    "PolicySpec",
    "SupportsPredict",
    "is_shielded",
    "list_policies",
    "load_policy",
    "load_policy_file",
    "load_run",
    "observation_shaping",
]

GoalGetter = Callable[[], Sequence[float] | np.ndarray]

#: Manifest file name inside the policies directory.
MANIFEST = "manifest.json"


class PolicyFileError(ValueError):
    """A policy file, run directory or policies directory that cannot give the policy asked for.

    The message names the file (or directory) and what is wrong with it: missing, truncated
    or not a policy file, a policy of another algorithm, a policy for another task.
    """


@runtime_checkable
class SupportsPredict(Protocol):
    """Anything with stable-baselines3's ``predict``: models, policies, or your own."""

    def predict(self, observation: np.ndarray, *args: Any, deterministic: bool = False, **kwargs: Any) -> Any:
        """Return ``(action, state)`` (SB3) or just the action for one observation."""
        ...


@dataclass(frozen=True)
class PolicySpec:
    """The transforms a policy was trained with (``config.json["transform"]`` of a run).

    Attributes:
        action_low: The env's lower action bounds ``(nu,)``.
        action_high: The env's upper action bounds ``(nu,)``.
        shaping: Observation shaping applied before ``predict``; None feeds the raw observation.
        action_normalized: The policy acts in ``[-1, 1]`` (mapped onto the box); if False its
            output is already in physical units and is only clipped to the box.
        goal: The goal used when no goal getter is given (the training default).
        action_dtype: dtype of the returned action (the env's action-space dtype).
    """

    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    shaping: ObservationShaping | None = None
    action_normalized: bool = True
    goal: tuple[float, ...] | None = None
    action_dtype: str = "float32"

    def __post_init__(self) -> None:
        low = np.asarray(self.action_low, dtype=np.float64)
        high = np.asarray(self.action_high, dtype=np.float64)
        if low.ndim != 1 or low.shape != high.shape or low.size == 0:
            raise ValueError(f"action_low/high must be equal-length 1-D, got {self.action_low}, {self.action_high}")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise ValueError(f"need finite action_low < action_high, got {self.action_low}, {self.action_high}")
        object.__setattr__(self, "action_low", tuple(low.tolist()))
        object.__setattr__(self, "action_high", tuple(high.tolist()))
        if self.goal is not None:
            object.__setattr__(self, "goal", tuple(float(g) for g in self.goal))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicySpec:
        """Build from the ``transform`` dict that ``train_rl.py`` writes."""
        obs = data.get("observation")
        shaping = None
        if obs is not None:
            shaping = ObservationShaping(
                tuple(obs["angle_indices"]), tuple(obs["position_indices"]), obs.get("body_frame_angle")
            )
        return cls(
            action_low=tuple(data["action_low"]),
            action_high=tuple(data["action_high"]),
            shaping=shaping,
            action_normalized=bool(data.get("action_normalized", True)),
            goal=None if data.get("goal") is None else tuple(data["goal"]),
            action_dtype=str(data.get("action_dtype", "float32")),
        )

    @classmethod
    def for_env(cls, env: Any, shaping: ObservationShaping | None = None, action_normalized: bool = True) -> PolicySpec:
        """The spec of a policy trained with ``scripts/train_rl.py`` on ``env`` (any SafeNav env, wrapped or not).

        ``shaping`` defaults to the training script's, :func:`observation_shaping`.
        """
        task = env.unwrapped.task
        if shaping is None:
            shaping = observation_shaping(task)
        space = env.unwrapped.action_space
        return cls(
            action_low=tuple(np.asarray(space.low, dtype=np.float64).tolist()),
            action_high=tuple(np.asarray(space.high, dtype=np.float64).tolist()),
            shaping=shaping,
            action_normalized=action_normalized,
            goal=tuple(task.goal.tolist()),
            action_dtype=str(space.dtype),
        )


def observation_shaping(task: Any) -> ObservationShaping:
    """The shaping ``scripts/train_rl.py`` trains with on a task model: angles as cos/sin, goal - position.

    The goal-relative position (the task's ``position_indices``) is also given in the
    frame of the task's first angle (the car's heading; the quadrotor's thrust direction).
    """
    angles = tuple(task.angle_indices)
    return ObservationShaping(angles, tuple(task.position_indices), body_frame_angle=angles[0] if angles else None)


def _env_goal_getter(env: Any) -> GoalGetter:
    task = env.unwrapped.task
    # Read the goal on every call: reset(options={"goal": ...}) moves it.
    return lambda: task.goal.detach().cpu().numpy()


class PolicyAgent:
    """An RL policy as an :class:`~agents.Agent`: raw observation in, action in the env's box out.

    Each ``act`` shapes the observation (angles -> cos/sin, ``goal - position``),
    calls ``model.predict(obs, deterministic=...)``, and maps the normalised
    action in ``[-1, 1]`` onto the env's box (``-1 -> low`` and ``+1 -> high``
    exactly). The result has shape ``(nu,)`` and the env's action dtype, and
    always lies inside the box.

    Args:
        model: An SB3 algorithm (``SAC``, ``PPO``, ``TD3``, ...), an SB3 policy, or any object
            with ``predict(obs, deterministic=...)`` returning ``(action, state)`` or an action.
        spec: The transforms the model was trained with.
        goal_fn: Returns the current goal (e.g. from the env's task, so a goal moved at reset is
            followed); defaults to ``spec.goal``.
        deterministic: Use the policy's mean/mode action (default). A stochastic agent reseeds
            torch's global generator in ``reset(seed)`` (SB3 samples from it) so episodes repeat.
    """

    def __init__(
        self,
        model: SupportsPredict,
        spec: PolicySpec,
        goal_fn: GoalGetter | None = None,
        deterministic: bool = True,
    ) -> None:
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"model must have a predict(obs, deterministic=...) method, got {type(model).__name__}")
        if spec.shaping is not None and spec.shaping.position_indices and goal_fn is None and spec.goal is None:
            raise ValueError("the policy's observation needs a goal: pass goal_fn or a spec with a goal")
        self.model = model
        self.spec = spec
        self.deterministic = bool(deterministic)
        self._goal_fn = goal_fn
        self._low = np.asarray(spec.action_low, dtype=np.float64)
        self._high = np.asarray(spec.action_high, dtype=np.float64)
        self._dtype = np.dtype(spec.action_dtype)

    @classmethod
    def for_env(cls, model: SupportsPredict, env: Any, deterministic: bool = True) -> PolicyAgent:
        """Wrap a model trained by ``scripts/train_rl.py`` for ``env``; the goal is read live from the env."""
        return cls(model, PolicySpec.for_env(env), goal_fn=_env_goal_getter(env), deterministic=deterministic)

    @property
    def nu(self) -> int:
        """Action dimension."""
        return self._low.size

    @property
    def fingerprint(self) -> str:
        """What identifies this agent beyond its type and spec: its weights and its action mode.

        ``weights=sha256:<hex>`` of the model's ``state_dict`` (each tensor's name, dtype, shape and
        bytes; an SB3 algorithm's ``policy``), ``weights=unknown`` for a model without one, then
        ``deterministic=<bool>``. :func:`agents.harness.records.describe` includes it, so a resume
        refuses the records of another policy (a retrained or re-shipped one) instead of taking them.
        It is computed on each call (the weights may have been trained further).
        """
        return f"weights={_weights_digest(self.model)} deterministic={self.deterministic}"

    def reset(self, seed: int | None = None) -> None:
        """Start an episode. The policies are memoryless; a stochastic agent reseeds torch."""
        if not self.deterministic and seed is not None:
            torch.manual_seed(int(seed))

    def observe(self, obs: np.ndarray) -> np.ndarray:
        """The model's input for one raw observation (the training-time shaping)."""
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim != 1:
            raise ValueError(f"observation must be 1-D (one env), got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"observation must be finite, got {x.tolist()}")
        if self.spec.shaping is None:
            return x.astype(np.float32)
        goal = self._goal_fn() if self._goal_fn is not None else self.spec.goal
        return self.spec.shaping.transform(x, goal)

    def act(self, obs: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """Return the action ``(nu,)`` for the raw observation ``obs``, inside the env's box."""
        del info  # the policy sees only the observation it was trained on
        out = self.model.predict(self.observe(obs), deterministic=self.deterministic)
        action = np.asarray(out[0] if isinstance(out, tuple) else out, dtype=np.float64).reshape(-1)
        if action.shape != (self.nu,):
            raise ValueError(f"model returned an action of shape {action.shape}, expected ({self.nu},)")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"model returned a non-finite action {action.tolist()}")
        if self.spec.action_normalized:
            u = denormalize_action(action, self._low, self._high)
        else:
            u = np.clip(action, self._low, self._high)
        # Casting to the box dtype could round a value just outside a float32 bound; clip again in that dtype.
        return np.clip(u.astype(self._dtype), self._low.astype(self._dtype), self._high.astype(self._dtype))


def _weights_digest(model: object) -> str:
    """``sha256:<hex>`` of ``model``'s (or its ``policy``'s) ``state_dict``, or ``unknown`` without one."""
    module = model if callable(getattr(model, "state_dict", None)) else getattr(model, "policy", None)
    state_dict = getattr(module, "state_dict", None)
    if not callable(state_dict):
        return "unknown"
    digest = hashlib.sha256()
    for name, value in state_dict().items():
        tensor = torch.as_tensor(value).detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + digest.hexdigest()


# --- loading -----------------------------------------------------------------------
def _algorithms() -> dict[str, Any]:
    from stable_baselines3 import PPO, SAC, TD3

    return {"sac": SAC, "ppo": PPO, "td3": TD3}


def _policy_class(algo: str) -> Any:
    classes = _algorithms()
    if algo not in classes:
        raise ValueError(f"unknown algo {algo!r}; known: {sorted(classes)}")
    return classes[algo].policy_aliases["MlpPolicy"]


def _load_policy(path: Path, algo: str) -> Any:
    """The SB3 policy in ``path``, loaded as ``algo``'s.

    Raises:
        PolicyFileError: the file is missing, not a policy file (truncated, garbage), or one of
            another algorithm (named when another loads it).
    """
    cls = _policy_class(algo)
    if not path.exists():
        raise PolicyFileError(f"policy file {path} does not exist")
    if not path.is_file():
        raise PolicyFileError(f"policy file {path} is a folder, not a policy file")
    try:
        return cls.load(str(path), device="cpu")
    # Unpickling a damaged or foreign file raises whatever the bytes lead to (OSError, EOFError,
    # RuntimeError from the zip reader, UnpicklingError, TypeError from the policy's constructor, ...).
    except Exception as err:
        cause = f"{type(err).__name__}: {err}"
    others = [name for name in _algorithms() if name != algo and _loads_as(path, name)]
    if others:
        raise PolicyFileError(f"policy file {path} is a {others[0].upper()} policy, not {algo.upper()} ({cause})")
    raise PolicyFileError(
        f"policy file {path} cannot be loaded as a {algo.upper()} policy: truncated, or not a policy file ({cause})"
    )


def _loads_as(path: Path, algo: str) -> bool:
    """Whether ``path`` loads as ``algo``'s policy (to name the algorithm of a file loaded as another)."""
    try:
        _policy_class(algo).load(str(path), device="cpu")
    except Exception:  # as in _load_policy: any failure means no
        return False
    return True


def _check_policy_fits(policy: Any, path: Path, spec: PolicySpec, env: Any | None) -> None:
    """Refuse a policy whose input or output size is not the task's: a policy for another task.

    The action size is checked against ``spec``; with an ``env``, the observation size against
    the env's observation as ``spec`` shapes it (at load, not at the first ``act``).

    Raises:
        PolicyFileError: naming the file, the sizes and, with an env, the env's id.
    """
    where = f" (env {getattr(getattr(env, 'spec', None), 'id', None) or type(env).__name__})" if env else ""
    acts = tuple(getattr(policy.action_space, "shape", ()) or ())
    nu = len(spec.action_low)
    if acts != (nu,):
        raise PolicyFileError(
            f"policy file {path} acts with shape {acts}, the task's input has shape ({nu},){where}: "
            "a policy for another task"
        )
    if env is None:
        return
    raw = int(np.prod(env.unwrapped.observation_space.shape))
    want = raw if spec.shaping is None else spec.shaping.shaped_size(raw)
    sees = tuple(getattr(policy.observation_space, "shape", ()) or ())
    if sees != (want,):
        raise PolicyFileError(
            f"policy file {path} observes shape {sees}, the env's shaped observation has shape ({want},){where}: "
            "a policy for another task"
        )


def load_policy_file(
    path: str | Path,
    algo: str,
    spec: PolicySpec,
    *,
    env: Any | None = None,
    deterministic: bool = True,
) -> PolicyAgent:
    """Load an SB3 policy file (``policy.save``) and wrap it as a :class:`PolicyAgent`.

    **Loading unpickles the file: only load files you trust.**

    Args:
        path: A ``policy.pt`` written by ``scripts/train_rl.py`` (SB3 ``BasePolicy.save``).
        algo: ``"sac"``, ``"ppo"`` or ``"td3"`` (selects the policy class).
        spec: The transforms the policy was trained with.
        env: If given, the goal is read live from ``env.unwrapped.task`` (else ``spec.goal``),
            and the env's action box must equal the spec's.
        deterministic: Act with the mean/mode action.

    Returns:
        The agent.

    Raises:
        ValueError: an unknown ``algo``.
        PolicyFileError: the file is missing, truncated or not a policy file, a policy of another
            algorithm, or one whose input or output sizes are not the task's; an ``env`` whose
            action box differs from the spec's.
    """
    path = Path(path)
    policy = _load_policy(path, algo)
    _check_policy_fits(policy, path, spec, env)
    policy.set_training_mode(False)
    goal_fn = None
    if env is not None:
        space = env.unwrapped.action_space
        if not (np.allclose(space.low, spec.action_low) and np.allclose(space.high, spec.action_high)):
            raise PolicyFileError(
                f"policy file {path}: env action box [{space.low}, {space.high}] differs from the policy's "
                f"[{spec.action_low}, {spec.action_high}]"
            )
        goal_fn = _env_goal_getter(env)
    return PolicyAgent(policy, spec, goal_fn=goal_fn, deterministic=deterministic)


def load_run(run_dir: str | Path, *, env: Any | None = None, deterministic: bool = True) -> PolicyAgent:
    """Load the policy of a ``scripts/train_rl.py`` run directory (``config.json`` + ``policy.pt``).

    **Loading unpickles the file: only load runs you trust.**

    Raises:
        PolicyFileError: no such directory, a missing or unreadable ``config.json``, or a
            policy file :func:`load_policy_file` refuses; a run for another task than ``env``'s.
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise PolicyFileError(f"run directory {run} does not exist")
    config = _read_json(run / "config.json", ("algo", "transform"))
    env_id = getattr(getattr(env, "unwrapped", None), "spec", None)
    if env is not None and env_id is not None and config.get("env_id") not in (None, env_id.id):
        raise PolicyFileError(f"run {run} trained a policy for {config['env_id']}, env is {env_id.id}")
    try:
        spec = PolicySpec.from_dict(config["transform"])
    except (KeyError, TypeError, ValueError) as err:
        raise PolicyFileError(f"{run / 'config.json'}: bad transform ({type(err).__name__}: {err})") from None
    return load_policy_file(run / "policy.pt", config["algo"], spec, env=env, deterministic=deterministic)


def _read_json(path: Path, keys: Sequence[str]) -> dict[str, Any]:
    """The JSON object in ``path``, which must hold ``keys``.

    Raises:
        PolicyFileError: ``path`` is missing, not JSON, not an object, or lacks a key (naming it).
    """
    if not path.is_file():
        raise PolicyFileError(f"{path} does not exist")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PolicyFileError(f"{path} is not valid JSON ({err})") from None
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        raise PolicyFileError(f"{path} must be a JSON object with {', '.join(keys)}; missing {', '.join(missing)}")
    return data


def _policies_dir(directory: str | Path | None) -> Path:
    if directory is not None:
        return Path(directory)
    return Path(str(resources.files("agents") / "policies"))


def is_shielded(entry: dict[str, Any]) -> bool:
    """Whether a manifest entry is the shielded-trained policy.

    Format-2 manifests store ``"shielded"``; format 1 (before the rename) stored the same
    flag as ``"cbf_trained"``, which is still read so older policy directories keep loading.
    """
    return bool(entry["shielded"] if "shielded" in entry else entry["cbf_trained"])


def list_policies(directory: str | Path | None = None) -> list[dict[str, Any]]:
    """The manifest entries of the shipped policies (or of ``directory``'s manifest).

    Raises:
        PolicyFileError: ``directory`` does not exist, or its manifest is not JSON or lacks its
            ``policies`` list, or an entry lacks ``file``, ``algo``, ``env_id`` or ``transform``
            (each named). A directory without a manifest lists nothing.
    """
    root = _policies_dir(directory)
    path = root / MANIFEST
    if directory is not None and not root.is_dir():
        raise PolicyFileError(f"policy directory {root} does not exist")
    if not path.exists():
        return []
    entries = _read_json(path, ("policies",))["policies"]
    if not isinstance(entries, list):
        raise PolicyFileError(f"{path}: 'policies' must be a list, got {type(entries).__name__}")
    for i, entry in enumerate(entries):
        missing = [k for k in _ENTRY_KEYS if not isinstance(entry, dict) or k not in entry]
        if missing:
            raise PolicyFileError(f"{path}: policies[{i}] lacks {', '.join(missing)}")
    return list(entries)


#: What every manifest entry must say (:func:`list_policies`).
_ENTRY_KEYS = ("file", "algo", "env_id", "transform")


def load_policy(
    algo: str,
    env_id: str,
    shielded: bool = False,
    *,
    env: Any | None = None,
    deterministic: bool = True,
    directory: str | Path | None = None,
) -> PolicyAgent:
    """Load a shipped policy as an agent for ``env_id``'s raw observations and action box.

    **Loading unpickles the policy file: only load files you trust** (the shipped ones are
    trained and written by ``scripts/train_rl.py``; see the manifest for how).

    Args:
        algo: ``"sac"`` or ``"ppo"`` (see :func:`list_policies` for what is shipped).
        env_id: ``"SafeNav/Unicycle-v0"`` or ``"SafeNav/QuadrotorRoom-v0"``.
        shielded: The policy trained with the CBF filter in the loop (``scripts/train_rl.py
            --shielded``), not the plain one. Whether the filter acts at deployment is
            the caller's choice (wrap ``env`` in ``wrappers.CBFSafetyFilter``).
        env: Optional env to act in (raw or CBF-wrapped): the goal is then read live from
            its task, so ``reset(options={"goal": ...})`` is followed; otherwise the
            training goal is used.
        deterministic: Act with the mean/mode action (default).
        directory: Another directory with a ``manifest.json`` (default: the shipped policies).

    Returns:
        A :class:`PolicyAgent`.

    Raises:
        KeyError: If no such policy is in the manifest (the message lists what is).
        PolicyFileError: a missing ``directory`` or manifest, a corrupt manifest or policy file
            (:func:`list_policies`, :func:`load_policy_file`); an ``env`` of another task.
    """
    root = _policies_dir(directory)
    entries = list_policies(directory)
    for entry in entries:
        if entry["algo"] == algo and entry["env_id"] == env_id and is_shielded(entry) == bool(shielded):
            if env is not None and getattr(env.unwrapped.spec, "id", env_id) != env_id:
                raise PolicyFileError(f"policy {root / entry['file']} is for {env_id}, env is {env.unwrapped.spec.id}")
            try:
                spec = PolicySpec.from_dict(entry["transform"])
            except (KeyError, TypeError, ValueError) as err:
                raise PolicyFileError(f"{root / MANIFEST}: bad transform of {entry['file']} ({err})") from None
            return load_policy_file(root / entry["file"], algo, spec, env=env, deterministic=deterministic)
    have = [(e["algo"], e["env_id"], is_shielded(e)) for e in entries]
    empty = f" ({root} has no {MANIFEST})" if not (root / MANIFEST).exists() else ""
    raise KeyError(f"no shipped policy ({algo!r}, {env_id!r}, shielded={shielded}); available: {have}{empty}")
