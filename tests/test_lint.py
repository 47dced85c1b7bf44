"""The code habits CI enforces: ``ruff check`` (lines of at most 100 columns, imports sorted,
pyflakes) over the package, tests, benchmarks and scripts, and ``mypy`` over the non-kernel code
of the package (``[tool.mypy]`` in pyproject.toml). Both run in the test command, so the
README's one test line is also the lint."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=1200)


@pytest.mark.slow
def test_ruff_check_passes() -> None:
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("ruff is not installed (the dev extra installs it)")
    res = _run([ruff, "check", "sp_gym", "tests", "benchmarks", "train", "examples"])
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]


@pytest.mark.slow
def test_mypy_passes() -> None:
    pytest.importorskip("mypy", reason="mypy is not installed (the dev extra installs it)")
    res = _run([sys.executable, "-m", "mypy"])
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-2000:]
