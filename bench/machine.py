"""The machine a benchmark runs on, as JSON-ready data.

A benchmark stores it under ``"machine"`` in its ``bench/results/<name>.json`` so that
``bench/report.py`` can say, in docs/benchmarks.md, where each figure was measured::

    from machine import with_machine          # bench scripts run as `python bench/bench_x.py`
    RESULTS.write_text(json.dumps(with_machine(results), indent=1))

Versions come from the installed distributions' metadata, so nothing heavy (torch) is imported.
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

NOT_INSTALLED = "not installed"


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


def with_machine(results: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``results`` with ``"machine"`` set to this machine; a machine already recorded is kept."""
    out = dict(results)
    out.setdefault("machine", machine_info())
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(machine_info(), indent=1))
