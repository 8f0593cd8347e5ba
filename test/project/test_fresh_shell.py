"""Snippets of the docs from a fresh shell after `make demo` (issue 26): bags/README.md's
`source scripts/ros_env.sh; ccnext-bag info bags/synthetic_stereo` was "command not found", since
nothing put the venv's tools on PATH."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _fresh_shell(script: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """``script`` in bash with a bare environment (no venv activated, a system PATH), in the checkout."""
    env = {"HOME": str(tmp_path), "PATH": "/usr/local/bin:/usr/bin:/bin", "LANG": "C.UTF-8"}
    return subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=240)


@pytest.mark.skipif(not (REPO / ".venv" / "bin" / "ccnext-bag").exists(), reason="no .venv (make setup)")
def test_ros_env_puts_the_venv_tools_on_path_for_the_bags_readme_snippet(tmp_path):
    snippet = "source scripts/ros_env.sh\nccnext-bag info bags/synthetic_stereo\n"
    assert snippet in (REPO / "bags" / "README.md").read_text()   # the snippet as the page has it
    result = _fresh_shell(snippet, tmp_path)
    assert result.returncode == 0, result.stderr
    assert "stereo rigs:" in result.stdout and "/stereo/left/image_rect" in result.stdout
    twice = _fresh_shell("source scripts/ros_env.sh; source scripts/ros_env.sh; echo $PATH", tmp_path)
    assert twice.stdout.strip().split(":").count(str(REPO / ".venv" / "bin")) == 1
