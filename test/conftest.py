"""Shared fixtures of the node tests: a private rclpy Context per test, bounded spinning.

Isolation: every pytest session gets its own DDS domain (derived from the pid, so two
developers' sessions on one machine rarely meet; ``DRILL_TWIN_TEST_DOMAIN`` pins it) and
discovery limited to this host (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, the Jazzy
replacement of ``ROS_LOCALHOST_ONLY``). Both are read when a Context is initialised, so
setting them here, before any test runs, covers in-process nodes and the subprocesses the
tests start (they inherit the environment).
"""
from __future__ import annotations

import os
from typing import Callable

import pytest

os.environ['ROS_DOMAIN_ID'] = os.environ.get('DRILL_TWIN_TEST_DOMAIN',
                                             str(1 + os.getpid() % 100))
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.pop('ROS_LOCALHOST_ONLY', None)  # deprecated in Jazzy; conflicts with the above


#: what ``nodes.runtime.prepare_middleware`` sets in the environment of the process that
#: calls it (``drill-twin lab`` and ``replay`` run in-process in tests), as the session
#: starts
DDS_VARS = ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_LOCALHOST_ONLY',
            'FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
DDS_ENVIRONMENT = {v: os.environ.get(v) for v in DDS_VARS}


def _restore_dds_environment() -> None:
    for var, value in DDS_ENVIRONMENT.items():
        if value is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = value


@pytest.fixture(autouse=True)
def _dds_environment():
    """Each test runs in the session's DDS environment (above), and so do the processes
    it starts: an in-process lab leaves its middleware set-up in os.environ (discovery
    range SYSTEM_DEFAULT, the package's profile file) -- a test asserting the LOCALHOST
    range failed after one in the CI run. Restored before the test too, because a module
    fixture (a lab run shared by a module's tests) is set up before this one."""
    _restore_dds_environment()
    yield
    _restore_dds_environment()


def spin_until(executor, predicate: Callable[[], bool], timeout: float,
               slice_s: float = 0.05) -> bool:
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` s pass; returns it."""
    from drill_twin.nodes.runtime import spin_until as spin
    return spin(executor, predicate, timeout, slice_s)


def spin_for(executor, seconds: float) -> None:
    """Spin for a fixed time (bounded)."""
    spin_until(executor, lambda: False, seconds)


def call_service(executor, client, request, timeout: float = 5.0):
    """Call a service through ``executor`` and return the response (fails on timeout)."""
    assert client.wait_for_service(timeout_sec=timeout), f'{client.srv_name} not available'
    future = client.call_async(request)
    executor.spin_until_future_complete(future, timeout_sec=timeout)
    assert future.done(), f'{client.srv_name} did not answer within {timeout} s'
    return future.result()


@pytest.fixture
def ros_context():
    """A private, initialised rclpy Context, shut down after the test."""
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


class Lab:
    """Nodes of one test, composed in one executor of the test's private context."""

    def __init__(self, context, executor_kind: str = 'events'):
        from drill_twin.nodes.runtime import make_executor
        self.context = context
        self.executor = make_executor(executor_kind, context)
        self.nodes: list = []

    def add(self, node_cls, *, params: dict | None = None, **kwargs):
        """Create ``node_cls(context=..., parameter_overrides=params)`` and add it."""
        from rclpy.parameter import Parameter
        overrides = [Parameter(k, value=v) for k, v in (params or {}).items()]
        node = node_cls(context=self.context, parameter_overrides=overrides, **kwargs)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def probe(self, name: str = 'probe'):
        """A plain node for test-side subscriptions, publishers and clients."""
        from rclpy.node import Node
        node = Node(name, context=self.context)
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, predicate, timeout: float) -> bool:
        return spin_until(self.executor, predicate, timeout)

    def spin_for(self, seconds: float) -> None:
        spin_for(self.executor, seconds)

    def call(self, client, request, timeout: float = 5.0):
        return call_service(self.executor, client, request, timeout)

    def close(self) -> None:
        from drill_twin.nodes.runtime import close_nodes
        close_nodes(self.nodes, self.executor)
        self.nodes = []


@pytest.fixture
def lab(ros_context):
    """A :class:`Lab` (EventsExecutor, as the executables use); torn down after the test."""
    lab = Lab(ros_context)
    try:
        yield lab
    finally:
        lab.close()


# -- recordings of the reader tests (test_columnar, test_dataset) ----------------------------
def simulated_recording(tmp_path_factory, folder: str, duration_s: float,
                        speed_rpm: float):
    """A ``drill-twin simulate`` file (every contract topic) of ``duration_s`` at
    ``speed_rpm``, in a fresh temporary ``folder``: the body of a module ``sim`` fixture."""
    from drill_twin.cli.main import main
    path = tmp_path_factory.mktemp(folder) / 'sim.mcap'
    assert main(['simulate', '--duration', f'{duration_s:g}', '--speed-rpm', f'{speed_rpm:g}',
                 '--out', str(path), '--no-progress']) == 0
    return path


def load_quietly(*args, **kwargs):
    """``load_recording(*args, **kwargs)`` with its DatasetWarnings silenced."""
    import warnings
    from drill_twin.recording.dataset import DatasetWarning, load_recording
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', DatasetWarning)
        return load_recording(*args, **kwargs)
