"""A reader that closes the pipe early (`ccnext-bag info BAG | head -1`) is a normal end of a tool
(issue 26): it ended in `error: [Errno 32] Broken pipe`, exit 1. Now no `error:` line, no traceback,
and the tool's own exit code (0 when its work succeeded), also under `set -o pipefail`."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ccnext_core.cli import quiet_closed_pipe

REPO = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
SAMPLE = REPO / "bags" / "synthetic_stereo"


def _run_with_closed_reader(command: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """Run ``command`` with its stdout a pipe whose read end is closed before the tool writes."""
    read, write = os.pipe()
    os.close(read)   # the reader is gone at once (the tool takes seconds to import)
    try:
        result = subprocess.run(command, stdout=write, stderr=subprocess.PIPE, text=True, cwd=cwd,
                                timeout=240)
    finally:
        os.close(write)
    return result


def _csv(path: Path, offset: float) -> Path:
    rows = ["image,abs_rel,a1,density"] + [f"img{i},{0.1 + offset + 0.01 * i},{0.9 - 0.01 * i},1.0"
                                           for i in range(12)]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize("tool", ["info", "process", "reindex", "help", "eval-compare", "bench",
                                  "export-help"])
def test_a_closed_pipe_ends_a_tool_quietly_with_its_own_exit_code(tmp_path, tool):
    commands = {
        "info": [str(BIN / "ccnext-bag"), "info", str(SAMPLE)],
        "process": [str(BIN / "ccnext-bag"), "process", str(SAMPLE), "-o", str(tmp_path / "out"),
                    "--params-file", str(REPO / "bags" / "synthetic_stereo.params.yaml"),
                    "--outputs", "depth", "--quiet"],
        "reindex": [str(BIN / "ccnext-bag"), "reindex", str(tmp_path / "copy")],
        "help": [str(BIN / "ccnext-bag"), "process", "--help"],
        "bench": [str(BIN / "ccnext-bench"), "model", "--sizes", "128x64", "--runs", "1", "--no-memory",
                  "--no-runtimes"],
        "export-help": [str(BIN / "ccnext-export"), "--help"],
        "eval-compare": [str(BIN / "ccnext-eval"), "--compare", str(_csv(tmp_path / "a.csv", 0.0)),
                         str(_csv(tmp_path / "b.csv", 0.05))],
    }
    if tool == "reindex":
        import shutil

        shutil.copytree(SAMPLE, tmp_path / "copy")
    result = _run_with_closed_reader(commands[tool], tmp_path)
    assert result.returncode == 0, result.stderr
    assert "error:" not in result.stderr and "Traceback" not in result.stderr, result.stderr
    assert "Broken pipe" not in result.stderr and "Exception ignored" not in result.stderr, result.stderr
    if tool == "process":   # the work was done all the same
        assert (tmp_path / "out" / "metadata.yaml").is_file()


def test_the_guard_keeps_the_exit_code_and_restores_the_streams(monkeypatch):
    read, write = os.pipe()
    os.close(read)
    stream = io.TextIOWrapper(io.FileIO(write, "w"), line_buffering=False)
    monkeypatch.setattr(sys, "stdout", stream)

    @quiet_closed_pipe
    def tool() -> int:
        for i in range(20000):   # far more than a pipe buffer
            print(f"line {i}")
        sys.stdout.flush()
        return 3

    assert tool() == 3
    assert sys.stdout is stream
    stream.close()
