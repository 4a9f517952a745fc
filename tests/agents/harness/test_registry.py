"""``agents.harness.registry``: one entry per key, an equal entry again a no-op, another refused unless replaced."""

import pytest

from agents.harness.registry import register_unique


def test_one_entry_per_key() -> None:
    registry: dict[str, tuple[int, ...]] = {}
    assert register_unique(registry, "a", (1,), "thing", replace=False) == (1,)
    assert register_unique(registry, "a", (1,), "thing", replace=False) == (1,)  # equal again: a no-op
    with pytest.raises(ValueError, match="thing 'a' is already registered to another entry; pass replace=True"):
        register_unique(registry, "a", (2,), "thing", replace=False)
    assert registry == {"a": (1,)}
    assert register_unique(registry, "a", (2,), "thing", replace=True) == (2,)
    assert registry == {"a": (2,)}
