"""The code passes the linter (`ruff check`, configured in pyproject.toml: 120 columns, rules E, F and I)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_check_passes():
    result = subprocess.run([sys.executable, "-m", "ruff", "check", "src", "tests", "bench", "plugins"], cwd=ROOT,
                            capture_output=True, text=True)
    assert "No module named ruff" not in result.stderr, "ruff is missing: pip install -e '.[test]'"
    assert result.returncode == 0, result.stdout + result.stderr
