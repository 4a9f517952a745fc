"""The tracer behind the compiled CBF conditions (``wrappers.cbf.codegen``): concurrency and float edge cases."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import torch

from wrappers import Barrier, SafetyFilter
from wrappers.cbf.codegen import compile_scalar_function


def test_concurrent_compilations_do_not_mix() -> None:
    """Threads compiling at once each get their own function's code (the builder is shared module state)."""

    def make(k: int):
        def fn(x: torch.Tensor) -> torch.Tensor:
            y = torch.sin(x[0]) * (k + 1)
            time.sleep(0.02)  # let the other threads run mid-trace
            return y + torch.cos(x[1]) * k

        return fn

    results: dict[int, object] = {}

    def run(k: int) -> None:
        try:
            results[k] = compile_scalar_function(make(k), [torch.zeros(2, dtype=torch.float64)])
        except Exception as exc:  # the test reports whatever went wrong
            results[k] = exc

    threads = [threading.Thread(target=run, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    x = [0.7, -0.3]
    for k in range(4):
        compiled = results[k]
        assert not isinstance(compiled, Exception), compiled
        got = compiled.flat(x)  # type: ignore[attr-defined]
        assert math.isclose(got[0], math.sin(0.7) * (k + 1) + math.cos(-0.3) * k, rel_tol=1e-12)


def test_infinite_intermediate_falls_back_instead_of_raising() -> None:
    """``cos(exp(800))``: Python's math raises on inf where torch gives NaN; the filter must not raise."""
    f = lambda x: torch.zeros_like(x)  # noqa: E731
    g = lambda x: torch.ones_like(x).unsqueeze(-1)  # noqa: E731
    barrier = Barrier(lambda x: 2.0 + torch.cos(torch.exp(x[..., 0])), 1)
    flt = SafetyFilter(f, g, [barrier], [-1.0], [1.0], state_dim=1)
    assert flt.backend == "compiled"
    u, result = flt.filter(np.array([800.0]), np.array([0.5]))
    assert np.all(np.isfinite(u)) and -1.0 <= float(u[0]) <= 1.0
    assert result.status == "nonfinite_condition"
    u, result = flt.filter(np.array([0.1]), np.array([0.5]))
    assert result.status != "nonfinite_condition" and float(u[0]) == 0.5
