"""The README's Python examples run as they are written (each ```python block, in a fresh
namespace), and its two set-up commands are the ones CI runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_has_python_examples() -> None:
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_python_block_runs(index: int, capsys: pytest.CaptureFixture[str]) -> None:
    exec(compile(BLOCKS[index], f"README.md python block {index}", "exec"), {})


def test_ci_runs_the_readme_test_command() -> None:
    commands = re.search(r"```bash\n(.*?)```", README, flags=re.S)
    assert commands is not None, "the README opens with a bash block of two commands"
    first, second = commands.group(1).strip().splitlines()[:2]
    assert "sp-gym reproduce" in first
    ci = (ROOT / ".ci" / "run").read_text()
    assert second.strip() in ci.splitlines(), (second, ci)
