"""Class attributes of a task model renamed in a release: the old name kept one release as a deprecated alias.

:class:`RenamedClassVar` reads the old name through to the new one; :func:`adopt_renamed` lets a
subclass written against the old name keep working. Both warn with a ``DeprecationWarning``.
"""

from __future__ import annotations

import warnings
from typing import Any

__all__ = ["RenamedClassVar", "adopt_renamed"]


class RenamedClassVar:
    """A class attribute's old name, read through to the new one (``new``) with a ``DeprecationWarning``."""

    def __init__(self, new: str) -> None:
        self.new = new

    def __set_name__(self, owner: type, name: str) -> None:
        self.old = name

    def __get__(self, obj: object, owner: type) -> Any:
        warnings.warn(f"{self.old} is deprecated: use {self.new}", DeprecationWarning, stacklevel=2)
        return getattr(owner, self.new)


def adopt_renamed(cls: type, old: str, new: str) -> None:
    """For ``__init_subclass__``: a value ``cls`` sets under the ``old`` name becomes its ``new`` one, with a warning.

    The subclass's own ``new`` wins where it sets both; the old name then reads through again.
    """
    value = cls.__dict__.get(old)
    if value is None or isinstance(value, RenamedClassVar):
        return
    warnings.warn(f"{cls.__name__}.{old} is deprecated: name it {new}", DeprecationWarning, 3)
    if new not in cls.__dict__:
        setattr(cls, new, value)
    alias = RenamedClassVar(new)
    alias.old = old
    setattr(cls, old, alias)
