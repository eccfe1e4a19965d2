"""Shared test environment.

DDS isolation: every pytest run picks a random ROS_DOMAIN_ID and keeps discovery on this host, so
parallel runs (other engineers, CI) do not see each other's nodes. The variables are set at import
time, before any test imports rclpy, and are inherited by every node process a test starts.

Markers: every test gets ``ros``, ``fem`` and ``slow`` from what it uses (see
``pytest_collection_modifyitems``), so that ``pytest -m "not ros and not fem and not slow"`` is the fast loop.
Hypothesis: the ``ci`` profile (derandomized, no deadline) is loaded when ``CI`` is set, ``dev`` otherwise;
``HYPOTHESIS_PROFILE`` names one explicitly.
"""
from __future__ import annotations

import ast
import functools
import inspect
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pytest
from hypothesis import settings

REPO_ROOT = Path(__file__).resolve().parents[1]

os.environ["ROS_DOMAIN_ID"] = str(random.SystemRandom().randint(1, 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["FASTDDS_BUILTIN_TRANSPORTS"] = "UDPv4"
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("VIRTUAL_ENV", sys.prefix)
os.environ["PYTHONUNBUFFERED"] = "1"
os.environ.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")

# Loaded here, before the test modules are imported: their @settings inherit from the profile active then.
# Both from Hypothesis's own defaults (under CI it makes its "ci" profile the default parent).
settings.register_profile("ci", settings.get_profile("default"), derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", settings.get_profile("default"), derandomize=False, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI") else "dev"))

# ------------------------------------------------------------------------------------------------ markers
ROS_FIXTURES = frozenset({"ros_node", "ros_context", "spawn"})
# modules that import rclpy (or its message packages) when imported
ROS_MODULES = ("rclpy", "std_msgs", "builtin_interfaces", "morl_interfaces.ros_io", "morl_control.ros", "sim_node.node")
FEM_MODULES = ("sim_node.fem", "sim_node.fem_validation")
FEM_NAMES = frozenset({"seed_fem_cache", "ccx"})
# Over ~10 s each here (pytest --durations=0 on the non-ros, non-fem set, 2 shared cores); node ids,
# a parametrized test by its base id.
SLOW_TESTS = frozenset({
    "test/test_nfq.py::test_expectation_deviation_off_policy_biased_on_policy_unbiased",  # 33 s
    "test/test_nfq.py::test_batched_learners_equal_each_learner_alone",  # 25 s per variant
    "test/test_nfq.py::test_same_seed_same_results_and_different_seed_differs",  # 18 s
    "test/test_nfq.py::test_reconfiguration_keeps_data_and_baseline_empties_it",  # 16 s
    "test/test_nfq.py::test_both_update_modes_learn_the_optimal_policy",  # 15 s per mode
    "test/test_nfq.py::test_checkpoint_round_trip_continues_identically",  # 10 s
    "test/test_nfq.py::test_retraining_in_small_prediction_and_fit_groups_changes_nothing",  # 22 s
    "test/test_nfq.py::test_relabelled_targets_follow_new_weights",  # 14 s
    "test/test_retrain_worker.py::test_worker_process_retrain_equals_thread_retrain_over_two_retrains",  # 30 s
    "test/test_retrain_worker.py::test_checkpoint_round_trip_after_a_worker_retrain_continues_identically",  # 14 s
    "test/test_retrain_worker.py::test_worker_crash_is_reported_and_the_worker_restarts",  # 11 s
    "test/test_log_repair.py::test_a_log_cut_anywhere_repairs_into_a_file_standard_readers_open",  # 14 s
    "test/test_log_repair.py::test_a_writer_killed_from_outside_at_a_random_moment_repairs",  # 13 s
    "test/test_study.py::test_sigterm_stops_the_worker_processes",  # 35 s
    "test/test_validation_holes.py::test_sigterm_to_the_study_process_group_ends_quietly",  # 13 s
})
# Fixtures that cost more than ~10 s to set up: a whole tiny study (100 s), a colcon build (10 s).
SLOW_FIXTURES = frozenset({"tiny_run", "workspace"})


def _imported_modules(tree: ast.AST) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _referenced_names(tree: ast.AST) -> set[str]:
    names = {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}
    names |= {node.attr for node in ast.walk(tree) if isinstance(node, ast.Attribute)}
    return names | {node.value for node in ast.walk(tree)
                    if isinstance(node, ast.Constant) and isinstance(node.value, str)}


@functools.cache
def _module_imports(path: Path) -> frozenset[str]:
    """Imports at a test module's top level (not inside its functions: those count per test)."""
    tree = ast.parse(path.read_text())
    top = [node for node in tree.body if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)]
    return frozenset(_imported_modules(ast.Module(body=top, type_ignores=[])))


@functools.cache
def _function_uses(function: Callable) -> tuple[frozenset[str], frozenset[str]]:
    """(imported modules, referenced names) of one test function's own body."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(function)))
    except (OSError, TypeError, SyntaxError):
        return frozenset(), frozenset()
    return frozenset(_imported_modules(tree)), frozenset(_referenced_names(tree))


def _names_any(modules: frozenset[str], prefixes: Sequence[str]) -> bool:
    return any(m == p or m.startswith(p + ".") for m in modules for p in prefixes)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        modules = _module_imports(Path(item.path))
        names: frozenset[str] = frozenset()
        function = getattr(item, "function", None)
        if function is not None:
            own_modules, names = _function_uses(function)
            modules = modules | own_modules
        if fixtures & ROS_FIXTURES or _names_any(modules, ROS_MODULES):
            item.add_marker(pytest.mark.ros)
        if _names_any(modules, FEM_MODULES) or (names | fixtures) & FEM_NAMES:
            item.add_marker(pytest.mark.fem)
        if item.nodeid.split("[", 1)[0] in SLOW_TESTS or fixtures & SLOW_FIXTURES:
            item.add_marker(pytest.mark.slow)


class NodeProcess:
    """A node started as its own process (own session, so that signals reach only it)."""

    def __init__(self, name: str, args: Sequence[str], log_dir: Path, env: dict[str, str] | None = None):
        self.name = name
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        full_env = dict(os.environ)
        full_env.update(env or {})
        self.popen = subprocess.Popen(
            list(args), stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO_ROOT, env=full_env,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout: float) -> bool:
        """True once ``text`` appears in the process output within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output():
                return True
            if not self.alive():
                return text in self.output()
            time.sleep(0.1)
        return False

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> int:
        """Send ``sig`` and wait; kills the process group if it does not exit in time."""
        if self.alive():
            os.killpg(self.popen.pid, sig)
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not exit within {timeout} s after signal {sig}:\n"
                                 f"{self.output()[-3000:]}") from None

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.name} did not finish within {timeout} s:\n{self.output()[-3000:]}") from None

    def kill(self) -> None:
        if self.alive():
            try:
                os.killpg(self.popen.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.popen.wait(10)
        self._log.close()


def python_module_command(module: str, *args: str) -> list[str]:
    """Command line running ``python -m module`` with the current interpreter (the venv's)."""
    return [sys.executable, "-m", module, *args]


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., NodeProcess]]:
    """Start node processes; every one is killed at test end, also when the test fails."""
    started: list[NodeProcess] = []

    def _spawn(name: str, args: Sequence[str], env: dict[str, str] | None = None) -> NodeProcess:
        proc = NodeProcess(name, args, tmp_path, env)
        started.append(proc)
        return proc

    yield _spawn
    for proc in started:
        proc.kill()


@pytest.fixture(scope="session")
def ros_context():
    """One rclpy context (one DDS participant) for the whole session: re-creating participants in
    one process made remote nodes miss the new one's subscriptions for a while."""
    rclpy = pytest.importorskip("rclpy")
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.shutdown(context=context)


@pytest.fixture
def ros_node(request: pytest.FixtureRequest, ros_context):
    """An rclpy node in the test process with a ``spin_until`` helper; destroyed at test end."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.executors import SingleThreadedExecutor

    context = ros_context
    node = rclpy.create_node(f"test_{request.node.name[:40]}".replace("[", "_").replace("]", "_")
                             .replace("-", "_"), context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin_until(predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=0.05)
        return predicate()

    node.spin_until = spin_until  # type: ignore[attr-defined]
    yield node
    executor.remove_node(node)
    executor.shutdown()
    node.destroy_node()


def wait_for_subscribers(node, publisher, count: int = 1, timeout: float = 20.0) -> None:
    """Block (spinning ``node``) until ``publisher`` has ``count`` matched subscriptions."""
    if not node.spin_until(lambda: publisher.get_subscription_count() >= count, timeout):
        raise AssertionError(f"{publisher.topic_name}: {publisher.get_subscription_count()} matched "
                             f"subscriptions after {timeout} s, expected {count}")


def wait_for_publishers(node, subscription, count: int = 1, timeout: float = 20.0) -> None:
    """Block until ``subscription`` has ``count`` matched publishers."""
    if not node.spin_until(lambda: subscription.get_publisher_count() >= count, timeout):
        raise AssertionError(f"{subscription.topic_name}: {subscription.get_publisher_count()} matched "
                             f"publishers after {timeout} s, expected {count}")


def seed_fem_cache(cache_dir: Path, run_id: str, dataset: Path = REPO_ROOT / "data" / "fe" / "cax8"):
    """Fill an FE result cache with every prefix of one committed CalculiX run (real FE numbers, no
    solve needed); returns (FemConfig of the dataset, the run's row)."""
    import numpy as np

    from sim_node import fem
    from sim_node import fem_validation as fv

    config = fv.dataset_config(dataset)
    row = next(r for r in fv.load_runs(dataset) if r["run_id"] == run_id)
    actions = [int(row[f"action_{k}"]) for k in range(5)]
    schedule = fem.actions_to_bhf(actions, config)
    observations = np.array([[0.0, 0.0, 0.0, config.process.pre_stage_bhf_kN]]
                            + [[row[f"punch_force_N_{k}"], row[f"blank_infeed_mm_{k}"], row[f"bh_offset_mm_{k}"],
                                schedule[k - 1]] for k in range(1, 6)])
    simulator = fem.FemSimulator(config, cache_dir=cache_dir)
    for length in range(1, 6):
        last = length == 5
        result = fem.FemResult(schedule[:length], float(row["friction"]), observations[:length + 1],
                               float(row["rim_draw_in_mm"]) if last else float("nan"),
                               float(row["min_thickness_mm"]) if last else float("nan"), bool(row["failed"]) and last,
                               complete=last)
        simulator.store(result)
    return config, dict(row, actions=actions)
