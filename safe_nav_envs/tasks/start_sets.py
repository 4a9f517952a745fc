"""A task model's start sets: the env's start distribution and the named sets the stress suite starts from.

:class:`StartSets` is the part of :class:`~safe_nav_envs.tasks.base.TaskModel` that draws
episode starts: the env's own distribution (:meth:`~StartSets.sample_initial_state`, or a
rejection sampler the vector env can batch), states uniform in the set the filter certifies
(``"certified"``) and a task's own sets (:attr:`~StartSets.START_SETS`).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Callable, Mapping, Sequence
from types import MappingProxyType
from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch
from torch import Tensor

__all__ = ["StartSets"]


class StartSets:
    """The start sets of a task model (a base of :class:`~safe_nav_envs.tasks.base.TaskModel`)."""

    #: The named start sets of the stress suite, name -> method ``(rng) -> (nx,)`` (:meth:`start_sets`): the
    #: env's start distribution and states uniform in the set the filter certifies; tasks add their own.
    START_SETS: ClassVar[Mapping[str, str]] = MappingProxyType(
        {"env": "sample_initial_state", "certified": "sample_certified_state"}
    )
    #: Rejection sampling of the start sets: candidates per round (one batched test) and rounds before giving up.
    REJECTION_BATCH: ClassVar[int] = 128
    REJECTION_ROUNDS: ClassVar[int] = 1000

    if TYPE_CHECKING:  # what the start sets need of the task model
        nx: int

        @abstractmethod
        def filter_certifies(self, x: Tensor) -> Tensor: ...

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw one start ``(nx,)`` float64 from the task's documented distribution.

        A task overrides either this method or the pair :meth:`initial_candidate` and
        :meth:`initial_accepted`; the default is rejection sampling with the pair: candidates
        from ``rng`` one at a time until one is accepted. The pair lets the vector env
        (``safe_nav_envs.envs.vector``) test the candidates of many envs in one batched call
        while drawing exactly the same starts from each env's generator.

        Raises:
            NotImplementedError: the task defines neither.
        """
        while True:
            x = self.initial_candidate(rng)
            if bool(self.initial_accepted(torch.as_tensor(x))):
                return x

    def initial_candidate(self, rng: np.random.Generator) -> np.ndarray:
        """One candidate start ``(nx,)`` float64 of the rejection sampler :meth:`sample_initial_state`.

        Raises:
            NotImplementedError: the task overrides :meth:`sample_initial_state` instead.
        """
        del rng
        raise NotImplementedError(
            f"{type(self).__name__} must define sample_initial_state, or initial_candidate and initial_accepted"
        )

    def initial_accepted(self, x: Tensor) -> Tensor:
        """Whether candidate starts ``x (..., nx)`` are accepted: bool ``(...)``; every candidate by default.

        Must not depend on the batch: a candidate's verdict is the same alone and in a batch.
        """
        return torch.ones(x.shape[:-1], dtype=torch.bool)

    @property
    def batched_starts(self) -> bool:
        """Whether :meth:`sample_initial_state` is the default rejection loop over :meth:`initial_candidate`.

        Only then can many generators' candidates be tested at once (the vector env's batched
        resets); a task (or instance) with its own sampler is drawn from one start at a time.
        """
        own = "sample_initial_state" in vars(self) or type(self).sample_initial_state is not (
            StartSets.sample_initial_state
        )
        return not own and type(self).initial_candidate is not StartSets.initial_candidate

    @staticmethod
    def accepted_by_all(x: Tensor, tests: Sequence[Callable[[Tensor], Tensor]]) -> Tensor:
        """``tests[0](x) & tests[1](x) & ...`` -> bool ``(...)``, each test run only where the earlier ones hold.

        One state ``(nx,)`` is tested as ``bool(t0(x)) and bool(t1(x))`` would; a batch
        ``(..., nx)`` runs each later test once, on the rows still accepted (so an expensive
        test runs only where a cheap one passed, as in a single rejection draw).
        """
        if x.dim() == 1:
            ok = torch.ones((), dtype=torch.bool)
            for test in tests:
                ok = torch.as_tensor(test(x)).to(torch.bool)
                if not bool(ok):
                    return ok
            return ok
        flat = x.reshape(-1, x.shape[-1])
        ok = torch.ones(flat.shape[0], dtype=torch.bool)
        for test in tests:
            rows = ok.nonzero().squeeze(-1)
            if rows.numel() == 0:
                break
            ok[rows] = torch.as_tensor(test(flat[rows])).to(torch.bool)
        return ok.reshape(x.shape[:-1])

    def start_sets(self) -> dict[str, Callable[[np.random.Generator], np.ndarray]]:
        """The named start sets (:attr:`START_SETS`), name -> ``rng -> (nx,)`` float64.

        ``"env"`` is :meth:`sample_initial_state` (what ``env.reset`` draws), ``"certified"``
        :meth:`sample_certified_state`; the stress suite (``agents.harness.stress``) runs every one.
        """
        return {name: getattr(self, method) for name, method in self.START_SETS.items()}

    def certified_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The box ``(low (nx,), high (nx,))`` that :meth:`sample_certified_state` draws in; tasks define it.

        Raises:
            NotImplementedError: the task defines none.
        """
        raise NotImplementedError(f"{type(self).__name__} defines no certified_box for sample_certified_state")

    def sample_certified_state(self, rng: np.random.Generator) -> np.ndarray:
        """A state ``(nx,)`` uniform in :meth:`certified_box` intersected with the set :meth:`filter_certifies`.

        Rejection sampling: uniform candidates in the box, the first one the filter certifies
        (so the draw is exactly uniform on the intersection); angles are drawn in ``[-pi, pi)``
        if the box spans them so.

        Raises:
            RuntimeError: no candidate of ``REJECTION_BATCH * REJECTION_ROUNDS`` was certified.
        """
        low, high = self.certified_box()
        return self.sample_accepted(rng, lambda r, n: r.uniform(low, high, size=(n, self.nx)), "certified_box")

    def sample_accepted(
        self, rng: np.random.Generator, draw: Callable[[np.random.Generator, int], np.ndarray], what: str
    ) -> np.ndarray:
        """The first of the candidates ``draw(rng, n) -> (n, nx)`` that :meth:`filter_certifies` (float64 ``(nx,)``).

        Candidates come in rounds of :attr:`REJECTION_BATCH` (one batched test per round), so the
        result is deterministic given ``rng``'s state and uniform on the accepted part of ``draw``'s
        distribution.

        Raises:
            RuntimeError: no candidate was accepted in :attr:`REJECTION_ROUNDS` rounds (``what`` names the set).
        """
        for _ in range(self.REJECTION_ROUNDS):
            candidates = np.asarray(draw(rng, self.REJECTION_BATCH), dtype=np.float64)
            ok = self.filter_certifies(torch.as_tensor(candidates)).numpy()
            if ok.any():
                return candidates[int(np.argmax(ok))].copy()
        n = self.REJECTION_BATCH * self.REJECTION_ROUNDS
        raise RuntimeError(f"{type(self).__name__}: none of {n} candidates in {what} is certified by the filter")
