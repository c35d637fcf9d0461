"""Every Python code block of the docs runs (``docs/*.md`` and README.md).

A block is a fenced ```` ```python ```` block; the blocks of one file run in order in one
namespace (a later block may use an earlier one's names), each in a fresh temporary
working folder. A block that raises fails the test with the file and the block's line.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
DOCS = sorted([*(ROOT / "docs").glob("*.md"), ROOT / "README.md"])
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def blocks(path: Path) -> list[tuple[int, str]]:
    """``(line, code)`` of every Python block of a Markdown file."""
    text = path.read_text(encoding="utf-8")
    return [(text[: m.start()].count("\n") + 2, m.group(1)) for m in FENCE.finditer(text)]


def test_the_docs_have_python_blocks() -> None:
    # the guide must keep its examples; a regex that stopped matching would make the
    # test below pass on nothing
    assert len(blocks(ROOT / "docs" / "guide.md")) >= 4


#: optional third-party packages a doc's examples need (its blocks skip without them)
EXTRAS = {"bpx.md": ("bpx",)}


@pytest.mark.parametrize("path", [p for p in DOCS if blocks(p)],
                         ids=lambda p: p.name)
def test_python_blocks_run(path: Path, tmp_path: Path) -> None:
    for extra in EXTRAS.get(path.name, ()):
        pytest.importorskip(extra)
    namespace: dict = {"__name__": "__docs__"}
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for line, code in blocks(path):
            try:
                exec(compile(code, f"{path.name}:{line}", "exec"), namespace)
            except Exception as err:
                pytest.fail(f"{path.name}, block at line {line}: {type(err).__name__}: {err}")
    finally:
        os.chdir(cwd)
