"""Run one console script (``.venv/bin/lerobot-train``) with many argument lists in one fresh interpreter.

Each run executes the script file as ``__main__`` with its own ``sys.argv``, as the interpreter runs it, and reports
what a shell user would see: the exit status and everything written to stdout/stderr (captured at the file
descriptors, so logging handlers and C libraries are included), an uncaught exception printed by ``sys.excepthook``
as the interpreter prints it. LeRobot's CLIs spend ~20 s importing torch, LeRobot and the plugin before they parse a
flag; one interpreter pays that once for a table of flags that each fail while parsing.
"""

from __future__ import annotations

import json
import os
import runpy
import subprocess
import sys
import tempfile
from pathlib import Path


def run_many(script: Path, argvs: list[list[str]], *, env: dict | None = None, cwd=None, timeout: float = 600):
    """[(exit status, combined output)] per argument list, all in one subprocess."""
    proc = subprocess.run([sys.executable, __file__, str(script), json.dumps(argvs)], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [tuple(r) for r in json.loads(proc.stdout.strip().splitlines()[-1])]


def _run_once(script: str, argv: list[str]) -> tuple[int, str]:
    with tempfile.TemporaryFile("w+") as out:
        sys.stdout.flush(), sys.stderr.flush()
        saved = os.dup(1), os.dup(2)
        os.dup2(out.fileno(), 1), os.dup2(out.fileno(), 2)
        sys.argv = [script, *argv]
        try:
            runpy.run_path(script, run_name="__main__")
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            if e.code is not None and not isinstance(e.code, int):
                print(e.code, file=sys.stderr)
        except BaseException:
            sys.excepthook(*sys.exc_info())
            code = 1
        finally:
            sys.stdout.flush(), sys.stderr.flush()
            os.dup2(saved[0], 1), os.dup2(saved[1], 2)
            os.close(saved[0]), os.close(saved[1])
        out.seek(0)
        return code, out.read()


if __name__ == "__main__":
    script, argvs = sys.argv[1], json.loads(sys.argv[2])
    results = [_run_once(script, argv) for argv in argvs]
    print(json.dumps(results))
