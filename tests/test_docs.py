"""The documentation's examples run: every Python block of the README and of each page in ``docs/``.

The blocks of one file run in order in one namespace (a page's later blocks may use what its
earlier ones built), in a temporary working directory (examples that write records write
there). A block whose first line is ``# not run: <why>`` is reported as skipped with that
reason: the one kind of block that cannot run here is the registration of a package the
reader writes (covered by ``tests/safe_nav_envs/test_new_task.py`` instead). Shell blocks
(the ``safe-nav`` commands) are not executed here; the CLI tests run those commands.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The README and every page of the documentation (``docs/results`` links to the results' tables, no code).
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_NOT_RUN = re.compile(r"# not run: (.+)")


def _blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", path.read_text(), flags=re.S | re.M)


def test_every_page_of_the_nav_exists_and_each_has_a_title() -> None:
    nav = re.findall(r":\s+(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)
    assert len(nav) >= 10
    for page in nav:
        assert (ROOT / "docs" / page).is_file(), page
        assert (ROOT / "docs" / page).read_text().lstrip().startswith(("#", "--8<--")), page


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_the_python_blocks_run(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = _blocks(path)
    if not blocks:
        pytest.skip(f"{path.name} has no Python block")
    monkeypatch.chdir(tmp_path)
    namespace: dict[str, object] = {"__name__": f"docs_{path.stem}"}
    skipped = []
    for i, block in enumerate(blocks):
        reason = _NOT_RUN.match(block)
        if reason:
            skipped.append(reason.group(1))
            continue
        exec(compile(block, f"{path.name} block {i}", "exec"), namespace)  # the documentation's own code
    if skipped:
        pytest.skip(f"{len(skipped)} block(s) not run: {'; '.join(skipped)}")
