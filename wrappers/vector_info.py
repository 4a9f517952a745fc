"""Gymnasium vector info dicts (dict of arrays with ``_key`` masks) split into one dict per env."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

__all__ = ["FINAL_KEYS", "info_rows"]

#: Keys of a same-step vector info that are not per-env step info.
FINAL_KEYS = frozenset({"final_obs", "final_info"})


def info_rows(infos: dict[str, Any], num_envs: int, skip: Iterable[str] = ()) -> list[dict[str, Any]]:
    """A Gymnasium vector info dict as one dict per env (what ``DictInfoToList`` makes).

    Entry ``k`` goes to env ``i``'s dict if its mask ``_k`` is set for ``i`` (or there is no
    mask); nested dicts (``final_info``) are split the same way.

    Args:
        infos: The vector info dict.
        num_envs: ``N``.
        skip: Top-level keys to leave out.

    Returns:
        ``N`` dicts; array rows are views of the vector info's arrays.
    """
    out: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    skipped = set(skip)
    for key, value in infos.items():
        if key.startswith("_") or key in skipped:
            continue
        mask = infos.get(f"_{key}")
        envs = range(num_envs) if mask is None else np.flatnonzero(mask)
        rows = info_rows(value, num_envs) if isinstance(value, dict) else value
        for i in envs:
            out[i][key] = rows[i]
    return out
