"""The README's worked examples run: the Python blocks of the sections named here, in order, in one namespace."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
#: Sections whose code blocks are complete programs (the others show fragments or long runs).
SECTIONS = ("### Bring your own env",)


def _blocks(heading: str) -> list[str]:
    text = README.read_text()
    start = text.index(heading)
    end = text.find("\n#", start + len(heading))
    return re.findall(r"```python\n(.*?)```", text[start : end if end > 0 else None], flags=re.S)


@pytest.mark.parametrize("heading", SECTIONS)
def test_readme_section_runs(heading: str) -> None:
    blocks = _blocks(heading)
    assert blocks, f"no python block under {heading!r}"
    namespace: dict[str, object] = {"__name__": "readme"}
    for block in blocks:
        exec(compile(block, f"README.md {heading}", "exec"), namespace)  # the README's own code
