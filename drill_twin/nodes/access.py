"""The drive's access checks on the ROS graph: who sends its commands, is another drive here.

What rclpy 7.1 gives to identify a sender: a subscription callback's message info holds
the stamps and sequence numbers but no publisher GID, and a service callback gets the
request without its header (writer GUID). No single message can be attributed, so the
check is on the graph: a command is obeyed only while every publisher of the command
topic (every client of the service) is a node on the allow-list
(:class:`~drill_twin.model.access.AllowList`); otherwise it is refused and counted
against the unlisted node(s). An endpoint whose node the graph does not name yet counts
as unlisted. Node names are not authenticated (no DDS security): see the README,
"Security".

:func:`other_drives` looks for another drive (a ``/drive/state`` publisher or a
``/drive/enable`` server) on the domain; the graph gives node names, not hosts.
"""
from __future__ import annotations

import math
import os
import time
from typing import Iterable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState

from drill_twin.errors import ConfigError, DrillTwinError
from drill_twin.model.access import UNKNOWN_NODE, AllowList
from drill_twin.nodes.qos import reliable

#: the drive's interfaces another drive on the domain would show
DRIVE_STATE_TOPIC = '/drive/state'
DRIVE_ENABLE_SERVICE = '/drive/enable'
#: how long a start-up check watches the graph before it decides that no drive is there, s
#: (another process appears within 0-3.0 s on one host: Fast DDS announces every 3 s)
DISCOVERY_WAIT = 4.0
#: (not shorter with the package's 0.5 s-announcement profile: how soon a running drive
#: shows up depends on ITS announcement period, which a new process cannot know -- a
#: drive with Fast DDS's defaults was missed by a 2 s watch every time)
#: environment variable overriding DISCOVERY_WAIT (s; 0: no start-up check)
CHECK_ENV = 'DRILL_TWIN_DRIVE_CHECK'
#: name prefix of the node a starting drive announces itself with
CLAIM_PREFIX = 'drive_claim_'


class DomainConflict(DrillTwinError):
    """Another drive is on this ROS domain."""


def fq_name(name: str, namespace: str) -> str:
    """``/ns/name`` of a node."""
    return namespace.rstrip('/') + '/' + name


def publisher_nodes(node: Node, topic: str) -> list[str]:
    """Fully qualified names of the nodes publishing ``topic`` (one per publisher)."""
    return [fq_name(i.node_name, i.node_namespace)
            for i in node.get_publishers_info_by_topic(topic)]


def _nodes_with(node: Node, service: str, lister) -> list[str]:
    out = []
    for name, ns in node.get_node_names_and_namespaces():
        try:
            names = lister(name, ns)
        except Exception:  # noqa: BLE001 - the node left the graph meanwhile
            continue
        if any(s == service for s, _ in names):
            out.append(fq_name(name, ns))
    return out


def client_nodes(node: Node, service: str) -> list[str]:
    """Fully qualified names of the nodes with a client of ``service``."""
    return _nodes_with(node, service, node.get_client_names_and_types_by_node)


def other_drives(node: Node) -> list[str]:
    """Drives on the domain other than ``node``: ``/drive/state`` publishers, enable servers,
    and the claims (:func:`claim_name`) of drives starting up before ``node``'s own claim."""
    me = fq_name(node.get_name(), node.get_namespace())
    found = set(publisher_nodes(node, DRIVE_STATE_TOPIC))
    found |= set(_nodes_with(node, DRIVE_ENABLE_SERVICE, node.get_service_names_and_types_by_node))
    mine = claim_key(node.get_name())
    if mine is not None:
        found |= {fq_name(n, ns) for n, ns in node.get_node_names_and_namespaces()
                  if (claim_key(n) or mine) < mine}
    found.discard(me)
    return sorted(found)


def claim_name() -> str:
    """Node name announcing a drive about to start: wall-clock ns and pid, so the earlier wins."""
    return f'{CLAIM_PREFIX}{time.time_ns()}_{os.getpid()}'


def claim_key(name: str) -> tuple[int, int] | None:
    """(start ns, pid) of a :func:`claim_name` (None for any other name)."""
    if not name.startswith(CLAIM_PREFIX):
        return None
    try:
        t_ns, pid = name[len(CLAIM_PREFIX):].split('_')
        return int(t_ns), int(pid)
    except ValueError:
        return None


def check_no_other_drive(node: Node, wait: float = DISCOVERY_WAIT) -> None:
    """Watch the graph for ``wait`` s; raise DomainConflict naming another drive if one is there.

    A drive counts when the graph shows it *and* ``/drive/state`` messages arrive (a drive
    killed less than a lease ago, 20 s in Fast DDS, stays in the graph but sends nothing), a
    claim (:func:`claim_name`) earlier than ``node``'s own whenever it is in the graph.
    Spins ``node`` on a private executor: it must not be in another one. Call it before the
    caller's own drive exists (a second drive of the same name is only told apart that way).
    """
    states = []
    sub = node.create_subscription(JointState, DRIVE_STATE_TOPIC, states.append,
                                   qos_profile_sensor_data)
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    t0 = time.monotonic()
    seen_at = None
    try:
        while True:
            found = other_drives(node)
            claims = [f for f in found if claim_key(f.rsplit('/', 1)[-1])]
            named = found and not any(UNKNOWN_NODE in f for f in found)
            now = time.monotonic()
            if found and seen_at is None:
                seen_at = now
            if claims and named or (named and states):
                break
            # wait the discovery time, and a while longer for a drive the graph shows
            if now - t0 >= wait and (seen_at is None or now - seen_at >= 1.5):
                break
            executor.spin_once(timeout_sec=0.1)  # a node's name follows its endpoints
    finally:
        executor.remove_node(node)
        executor.shutdown()
        node.destroy_subscription(sub)
    if not claims and not states:
        return
    if states and len(claims) < len(found):
        found = [f for f in found if f not in claims]  # a running drive's claim: no news
    found = ['a node the graph does not name yet' if UNKNOWN_NODE in f
             else f'a drive starting up ({f})' if f in claims else f for f in found]
    domain = node.context.get_domain_id()
    raise DomainConflict(
        f'another drive is on ROS domain {domain}: {", ".join(found)} (host unknown: the '
        f'ROS graph names nodes, not hosts); run on a free domain, e.g. '
        f'--domain-id {domain + 1 if domain < 232 else 1}, or stop the other drive')


def check_time() -> float:
    """The start-up check's watch time, s: ``DRILL_TWIN_DRIVE_CHECK`` (0: off) or the default.

    The default is :data:`DISCOVERY_WAIT`. A killed drive is never seen by a new process
    (a dead participant announces nothing), so a restart always costs this wait; a
    supervisor that restarts a drive at once and knows its domain holds one drive may set
    0 (the restart then skips the wait).
    """
    text = os.environ.get(CHECK_ENV, '')
    if not text:
        return DISCOVERY_WAIT
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 60.0:
        raise ConfigError(f'{CHECK_ENV}={text!r} is invalid: allowed [0, 60] s (0: no check)')
    return value


def refuse_second_drive(context=None, wait: float | None = None) -> Node:
    """:func:`check_no_other_drive` from a claim node of ``context`` (rclpy's default).

    ``wait`` defaults to :func:`check_time` (0: no check). Returns the claim node: keep it
    until the drive exists (a drive starting meanwhile sees the claim and refuses);
    destroyed here when the check fails.
    """
    wait = check_time() if wait is None else wait
    claim = Node(claim_name(), context=context)
    if wait <= 0.0:
        return claim
    try:
        check_no_other_drive(claim, wait)
    except BaseException:
        claim.destroy_node()
        raise
    return claim


class CommandGate:
    """The allow-list applied to a node's command topic and services, refusals published.

    Parameters
    ----------
    node : rclpy.node.Node
        The drive (its graph view, logger, and the ``drive/access`` publisher).
    allowed : iterable of str
        The allow-list (:class:`~drill_twin.model.access.AllowList`).

    Logs an error (every 10 s) while the graph shows another ``/drive/state`` publisher.
    Publishes ``drive/access`` (diagnostic_msgs/DiagnosticArray, reliable, at 1 Hz from
    the first refusal on): one status, key = sender, value = refused commands so far.
    """

    def __init__(self, node: Node, allowed: Iterable[str]):
        self.node = node
        self.acl = AllowList(allowed)
        self._pub = None
        node.get_logger().info(
            'commands obeyed from ' + ("every node (allowed_commanders: ['*'])"
                                       if self.acl.anyone else ', '.join(self.acl.names)))
        node.create_timer(1.0, self._report)

    def topic_allowed(self, topic: str) -> bool:
        """True if every publisher of ``topic`` may command; else count, log and False."""
        if self.acl.anyone:
            return True
        senders = publisher_nodes(self.node, topic)
        return self._decide(senders, topic)

    def service_allowed(self, service: str) -> bool:
        """True if every client of ``service`` may command; else count, log and False."""
        if self.acl.anyone:
            return True
        return self._decide(client_nodes(self.node, service), service)

    def _decide(self, senders: list[str], what: str) -> bool:
        unlisted = self.acl.unlisted(senders) if senders else []
        if senders and not unlisted:
            return True
        label = self.acl.refuse(unlisted, what)
        self.node.get_logger().warning(
            f'{what} from {label} refused: not on allowed_commanders '
            f'{list(self.acl.names)} ({self.acl.refused[label]} refused from it so far)',
            throttle_duration_sec=1.0)
        return False

    def _report(self) -> None:
        drives = publisher_nodes(self.node, DRIVE_STATE_TOPIC)
        if len(drives) > 1:  # one started despite the start-up check (at the same moment)
            self.node.get_logger().error(
                f'{len(drives)} publishers of {DRIVE_STATE_TOPIC} in the graph '
                f'({", ".join(sorted(drives))}): another drive is on this domain (or one '
                'that died less than a DDS lease ago)',
                throttle_duration_sec=10.0)
        total = self.acl.total_refused
        if not total:
            return
        if self._pub is None:  # created at the first refusal: a lab without any has no topic
            self._pub = self.node.create_publisher(DiagnosticArray, 'drive/access',
                                                   reliable(10))
        status = DiagnosticStatus(level=DiagnosticStatus.WARN, name='drive access',
                                  message=f'{total} commands refused',
                                  hardware_id=self.node.get_fully_qualified_name())
        status.values = [KeyValue(key=k, value=str(v)) for k, v in self.acl.refused.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self._pub.publish(msg)
