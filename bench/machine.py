"""The machine a benchmark runs on, as JSON-ready data.

A benchmark stores it under ``"machine"`` in its ``bench/results/<name>.json`` so that
``bench/report.py`` can say, in docs/benchmarks.md, where each figure was measured, and under ``"code"``
the commit it started from (taken when a benchmark imports this module: a learned policy can change
with round-off, so a result is reproducible only from its own code)::

    from machine import with_machine          # bench scripts run as `python bench/bench_x.py`
    RESULTS.write_text(json.dumps(with_machine(results), indent=1))

Versions come from the installed distributions' metadata, so nothing heavy (torch) is imported.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

NOT_INSTALLED = "not installed"
REPO = Path(__file__).resolve().parents[1]
# Paths a benchmark writes or documents: changes there do not make its code differ from the commit.
NOT_CODE = (":(exclude)bench/results", ":(exclude)results", ":(exclude)*.md")


def _version(distribution: str) -> str:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return NOT_INSTALLED


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _os_name() -> str:
    try:
        for line in Path("/etc/os-release").read_text(errors="replace").splitlines():
            if line.startswith("PRETTY_NAME="):
                return line.split("=", 1)[1].strip().strip('"')
    except OSError:
        pass
    return f"{platform.system()} {platform.release()}".strip()


def _usable_cpus() -> int | None:
    # The cores this process may run on (a container or taskset can hold fewer than the machine has).
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count()


def machine_info() -> dict[str, Any]:
    """CPU model, core counts, architecture, OS, Python, torch and numpy versions."""
    return {
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": _usable_cpus(),
        "arch": platform.machine(),
        "os": _os_name(),
        "python": platform.python_version(),
        "torch": _version("torch"),
        "numpy": _version("numpy"),
    }


def code_revision(repo: Path = REPO) -> dict[str, Any]:
    """The checkout's commit and whether its code differs from it (``modified``; results and docs do not
    count); ``{"commit": "unknown", "modified": None}`` outside a git checkout or without git."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30,
                              check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        modified = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", *NOT_CODE))
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown", "modified": None}
    return {"commit": commit, "modified": modified}


CODE_AT_START = code_revision()  # a benchmark imports this module as it starts


def with_machine(results: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``results`` with ``"machine"`` set to this machine and ``"code"`` to the commit the
    benchmark started from; a machine or code already recorded is kept."""
    out = dict(results)
    out.setdefault("machine", machine_info())
    out.setdefault("code", dict(CODE_AT_START))
    return out


if __name__ == "__main__":
    import json

    print(json.dumps({"machine": machine_info(), "code": CODE_AT_START}, indent=1))
