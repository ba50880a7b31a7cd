"""The code style is enforced: ruff's lint rules and its formatter (pyproject.toml)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True)


def test_ruff_lint_passes():
    result = _ruff("check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_is_applied():
    result = _ruff("format", "--check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_library_never_imports_server():
    offenders = [
        str(path.relative_to(ROOT))
        for path in (ROOT / "ultradp").rglob("*.py")
        if any(line.lstrip().startswith(("import server", "from server")) for line in path.read_text().splitlines())
    ]
    assert offenders == []
