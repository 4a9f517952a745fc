"""The batched L-BFGS (agents/lbfgs.py): known first iterations of both line-search rules, rows independent."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from agents.lbfgs import lbfgs_init, lbfgs_iteration


def _half_square(z: Tensor, ctx: Tensor) -> tuple[Tensor, Tensor]:
    """``f = 0.5 |z|^2`` per row (``ctx`` unused), and its gradient ``z``."""
    del ctx
    return 0.5 * (z * z).sum(-1), z.clone()


def _first_iteration(z0: list[list[float]], steps: tuple[float, ...], first: bool) -> tuple[Tensor, Tensor]:
    z = torch.tensor(z0, dtype=torch.float64)
    f, g = _half_square(z, z)
    state = lbfgs_init(z, f, g, history=4, tol_grad=1e-12)
    out = lbfgs_iteration(
        _half_square, state, z.new_zeros(z.shape[0], 1), torch.tensor(steps, dtype=torch.float64),
        c1=1e-4, tol_grad=1e-12, tol_change=0.0, first=first,
    )  # fmt: skip
    return out.z, out.iterations


@pytest.mark.parametrize(("first", "want"), [(False, 0.0), (True, 0.5)])
def test_the_rule_picks_the_lowest_or_the_first_accepted_trial(first: bool, want: float) -> None:
    """At ``z = 1`` without memory the direction is ``-1``: step 0.5 gives 0.125, step 1 the minimum 0.

    Both steps pass Armijo; the lowest is step 1 (``z = 0``), the first in the order given is 0.5.
    Step 4 (``z = -3``, value 4.5) is never accepted; it leads the order and is skipped by both.
    """
    z, iterations = _first_iteration([[1.0]], (4.0, 0.5, 1.0), first)
    assert z.item() == want
    assert iterations.tolist() == [1]


def test_rows_are_independent_under_both_rules() -> None:
    rows = [[1.0, 0.0], [0.0, -2.0], [0.3, 0.4]]
    for first in (False, True):
        batched, _ = _first_iteration(rows, (4.0, 0.5, 1.0), first)
        for i, row in enumerate(rows):
            alone, _ = _first_iteration([row], (4.0, 0.5, 1.0), first)
            torch.testing.assert_close(batched[i], alone[0], atol=0, rtol=0)


def test_no_accepted_trial_leaves_the_row_done_and_unchanged() -> None:
    for first in (False, True):
        z, iterations = _first_iteration([[1.0]], (4.0, 3.0), first)  # values 4.5 and 2.0 > 0.5: both rejected
        assert z.item() == 1.0 and iterations.tolist() == [0]
