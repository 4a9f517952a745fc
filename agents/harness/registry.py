"""One rule for the harness's registries (experiments by task, agent kinds by key): a key holds one entry.

Registering an equal entry again is a no-op (a module imported twice); another entry under a held key is
refused unless the caller says ``replace=True``.
"""

from __future__ import annotations

from typing import TypeVar

__all__ = ["register_unique"]

_Entry = TypeVar("_Entry")


def register_unique(registry: dict[str, _Entry], key: str, entry: _Entry, what: str, *, replace: bool) -> _Entry:
    """Put ``entry`` under ``key`` in ``registry`` and return it.

    Args:
        registry: The registry (mutated).
        key: The entry's key.
        entry: The entry (compared with ``==`` to one already held).
        what: What a key names, for the error, e.g. ``"agent kind"``.
        replace: Replace another entry under ``key`` instead of refusing it.

    Raises:
        ValueError: ``key`` already holds another entry and ``replace`` is false, naming the key.
    """
    other = registry.get(key)
    if other is not None and other != entry and not replace:
        raise ValueError(f"{what} {key!r} is already registered to another entry; pass replace=True")
    registry[key] = entry
    return entry
