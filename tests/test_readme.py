"""Every ```python block of the README and of the docs' guide pages runs (a newcomer copies them first)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["README.md", "docs/guide.md", "docs/concepts.md"]
BLOCKS = [(page, i, block) for page in PAGES
          for i, block in enumerate(re.findall(r"```python\n(.*?)```", (ROOT / page).read_text(), flags=re.S))]


def test_the_readme_has_a_python_block():
    assert any(page == "README.md" for page, _, _ in BLOCKS)
    assert len(BLOCKS) >= 3


@pytest.mark.slow
@pytest.mark.parametrize("page, index, block", BLOCKS, ids=[f"{p}:{i}" for p, i, _ in BLOCKS])
def test_block_runs(page, index, block, capsys):
    exec(compile(block, f"{page} block {index}", "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out  # each block prints what it shows
