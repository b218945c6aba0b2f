"""The snippets the README and docs/environments.md show run as they are written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _blocks(path: Path, needle: str) -> list[str]:
    blocks = re.findall(r"```python\n(.*?)```", path.read_text(), re.S)
    found = [b for b in blocks if needle in b]
    assert found, f"{path.name} has no python block with {needle!r}"
    return found


@pytest.mark.parametrize("page, needle", [("README.md", "env.render()"),
                                          ("docs/environments.md", "VecFrameStack")])
def test_the_snippet_runs(page, needle):
    for code in _blocks(ROOT / page, needle):
        scope: dict = {}
        exec(compile(code, f"{page} ({needle})", "exec"), scope)
        for value in scope.values():          # close what the snippet opened
            close = getattr(value, "close", None)
            if callable(close) and hasattr(value, "step") and not isinstance(value, type):
                close()
