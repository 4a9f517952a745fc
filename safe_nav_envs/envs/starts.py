"""The vector env's per-env start generators: env ``i`` draws exactly the starts of a single env seeded alike.

A single env's starts depend on nothing but its generator ``np_random``: a reset
without ``initial_state`` calls ``task.sample_initial_state(np_random)`` and nothing
else draws from it. :class:`StartStreams` holds one such generator per env of the
vector env, seeded as ``gymnasium.utils.seeding.np_random`` seeds a single env's, and
returns each env's next start together with the generator state a single env would
be left in.

A task whose sampler is the default rejection loop over ``initial_candidate`` and
``initial_accepted`` (``task.batched_starts``) is sampled in batches: the candidates
of every env that needs a start are drawn from its own generator, in the order the
single env draws them, and tested in one ``initial_accepted`` call; each env's starts
are the accepted candidates of its stream, in order, which is exactly what repeated
single draws return. Because the starts depend on the generator alone, each env also
keeps up to :attr:`StartStreams.depth` further starts ready, drawn from a copy of its
generator, each with the generator state before and after it: a start is used only if
the env's generator is still in the state it was drawn from, and using it moves the
generator to the state after it. The batched test costs about the same for a few
candidates as for hundreds (DECISIONS.md#vector-env), so starts drawn ahead turn one test
per reset into one per many resets. A task
with its own ``sample_initial_state`` is drawn one start at a time.

This assumes what holds for the shipped tasks: the start distribution does not
change between draws. The vector env drops the starts drawn ahead whenever it moves
a goal or reseeds an env; a caller that changes the task model in place otherwise
should reseed (``reset(seed=...)``).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from gymnasium.utils import seeding

from safe_nav_envs.envs.base import SafeNavEnv

__all__ = ["StartStreams"]


class _Start(NamedTuple):
    """One start drawn ahead, with its generator's state before and after the draw."""

    state: np.ndarray
    before: Mapping[str, Any]
    after: Mapping[str, Any]


class StartStreams:
    """One start generator per env, each equal to a single env's ``np_random``.

    Args:
        env: The single env whose start sampler (``_draw_start``, ``task``) is used.
        n: Number of envs.
        depth: Starts each env keeps ready beyond the one it needs, when a batched draw
            is made for a reset without a seed (``draw(..., ahead=True)``).

    Attributes:
        rngs: The envs' generators (``None`` until first used); the vector env's ``np_random``.
        seeds: The seeds they were made from (``None``: fresh entropy, drawn on first use).
    """

    #: Prior of the candidates' acceptance rate, before any was tested.
    PRIOR_ACCEPTANCE: float = 0.5

    def __init__(self, env: SafeNavEnv, n: int, depth: int = 4) -> None:
        if depth < 0:
            raise ValueError(f"depth must be >= 0, got {depth}")
        self.env = env
        self.depth = depth
        self.rngs: list[np.random.Generator | None] = [None] * n
        self.seeds: list[int | None] = [None] * n
        self._ready: list[deque[_Start]] = [deque() for _ in range(n)]
        # Copies of the generators that draw ahead, positioned after each env's last ready start when
        # _placed[i]; kept between draws because copying a generator costs more than moving one.
        self._heads: list[np.random.Generator | None] = [None] * n
        self._placed = [False] * n
        self._tested = 0
        self._accepted = 0

    def seed(self, i: int, seed: int | None) -> None:
        """Seed env ``i``'s generator as ``Env.reset(seed=seed)`` does (``None``: keep it)."""
        if seed is not None:
            self.use(i, *seeding.np_random(seed))

    def use(self, i: int, rng: np.random.Generator, seed: int | None) -> None:
        """Give env ``i`` the generator ``rng`` made from ``seed`` (what was drawn ahead for it is dropped)."""
        self.rngs[i], self.seeds[i] = rng, seed
        self.discard(i)

    def generator(self, i: int) -> np.random.Generator:
        """Env ``i``'s generator; created from fresh entropy on first use, as ``Env.np_random`` is."""
        rng = self.rngs[i]
        if rng is None:
            rng, self.seeds[i] = seeding.np_random()
            self.rngs[i] = rng
        return rng

    def discard(self, i: int | None = None) -> None:
        """Drop the starts drawn ahead for env ``i`` (every env if ``None``)."""
        for j in range(len(self.rngs)) if i is None else (i,):
            self._ready[j].clear()
            self._placed[j] = False

    def draw(self, envs: Sequence[int], ahead: bool) -> np.ndarray:
        """The next start of each env in ``envs`` (distinct indices): float64 ``(len(envs), nx)``.

        Each env's generator ends where ``len`` single draws would leave it. With
        ``ahead``, a batched draw also refills every env's ready starts up to
        :attr:`depth` (for resets without a seed, whose envs will need more).
        """
        if not self.env.task.batched_starts:
            return np.stack([self.env._draw_start(self.generator(i)) for i in envs])
        out: list[np.ndarray | None] = [self._pop(i) for i in envs]
        missing = [i for i, s in zip(envs, out, strict=True) if s is None]
        if missing:
            want = dict.fromkeys(missing, 1)
            if ahead:
                for j, rng in enumerate(self.rngs):
                    if rng is not None:
                        want[j] = want.get(j, 0) + self.depth - len(self._ready[j])
            self._fill(want)
            out = [self._pop(i) if s is None else s for i, s in zip(envs, out, strict=True)]
        return np.stack(out)  # type: ignore[arg-type]

    def _pop(self, i: int) -> np.ndarray | None:
        """Env ``i``'s next ready start, if its generator is still where that start was drawn from."""
        rng = self.generator(i)
        ready = self._ready[i]
        if ready and ready[0].before == rng.bit_generator.state:
            start = ready.popleft()
            rng.bit_generator.state = start.after
            return start.state
        if ready:  # someone drew from the generator in between: what was drawn ahead no longer follows
            self.discard(i)
        return None

    def _fill(self, want: dict[int, int]) -> None:
        """Append ``want[i]`` starts to env ``i``'s ready starts, testing every env's candidates at once per round."""
        task = self.env.task
        pending = {i: c for i, c in want.items() if c > 0}
        for i in pending:
            if not self._ready[i]:
                self._placed[i] = False  # draw on from the generator itself, wherever it is now
        while pending:
            rate = (self._accepted + self.PRIOR_ACCEPTANCE) / (self._tested + 1)
            candidates: list[np.ndarray] = []
            afters: list[Mapping[str, Any]] = []
            spans: list[tuple[int, int, int]] = []
            for i, count in pending.items():
                head = self._head(i)
                # Enough candidates that most envs finish in this round.
                m = min(math.ceil((count + 2) / max(rate, 0.05)), 64 * (count + 2))
                spans.append((i, len(candidates), m))
                for _ in range(m):
                    candidates.append(task.initial_candidate(head))
                    afters.append(head.bit_generator.state)
            stacked = np.stack(candidates)
            ok = task.initial_accepted(torch.as_tensor(stacked)).numpy()
            self._tested += ok.size
            self._accepted += int(ok.sum())
            # Wrapped in one call: wrap_angles is elementwise, the same alone and in a batch.
            starts = self.env._as_start(stacked[ok])
            taken = np.cumsum(ok) - 1  # row of each accepted candidate in starts
            for i, first, m in spans:
                ready = self._ready[i]
                before = ready[-1].after if ready else self.generator(i).bit_generator.state
                accepted = np.flatnonzero(ok[first : first + m]) + first
                # Every accepted candidate is a later start of this env (more than wanted is kept, not redrawn).
                for j in accepted:
                    ready.append(_Start(starts[taken[j]], before, afters[j]))
                    before = afters[j]
                pending[i] -= accepted.size
                if pending[i] <= 0:
                    # Back to just after the last start: the rejected candidates behind it belong to the next.
                    self._head(i).bit_generator.state = afters[accepted[-1]]
                    del pending[i]

    def _head(self, i: int) -> np.random.Generator:
        """The copy of env ``i``'s generator that draws ahead, positioned after its last ready start."""
        head = self._heads[i]
        if head is None:
            head = copy.deepcopy(self.generator(i))
            self._heads[i] = head
        elif not self._placed[i]:
            head.bit_generator.state = self.generator(i).bit_generator.state
        self._placed[i] = True
        return head
