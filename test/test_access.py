"""Who may command the drive: the allow-list on commands and services, one drive per domain."""
from __future__ import annotations

import os
import re
import subprocess
import sys
import threading

import pytest

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from drill_twin.errors import ConfigError  # noqa: E402
from drill_twin.model.access import AllowList  # noqa: E402
from drill_twin.nodes.access import DomainConflict, check_no_other_drive  # noqa: E402
from drill_twin.nodes.servo_drive import ServoDriveNode  # noqa: E402

LAB_ACL = {'allowed_commanders': ['operator']}


class Commander:
    """A node with the drive's command publisher and service clients."""

    def __init__(self, lab, name: str):
        self.lab = lab
        self.node = lab.probe(name)
        self.cmd = self.node.create_publisher(Float64, 'drive/command', 10)
        self.enable_cli = self.node.create_client(SetBool, 'drive/enable')
        self.estop_cli = self.node.create_client(Trigger, 'drive/estop')
        self.reset_cli = self.node.create_client(Trigger, 'drive/reset')

    def enable(self, on: bool = True):
        return self.lab.call(self.enable_cli, SetBool.Request(data=on))

    def command(self, value: float, drive) -> None:
        """Publish ``value`` and spin until the drive has had time to take it."""
        assert self.lab.spin_until(lambda: self.cmd.get_subscription_count() > 0, 5.0)
        self.cmd.publish(Float64(data=value))
        self.lab.spin_for(0.3)

    def leave(self) -> None:
        """Remove this node from the graph (and wait until the drive's graph shows it gone)."""
        self.lab.nodes.remove(self.node)
        self.lab.executor.remove_node(self.node)
        name = self.node.get_name()
        self.node.destroy_node()
        drive = self.lab.nodes[0]
        assert self.lab.spin_until(
            lambda: name not in drive.get_node_names(), 5.0), f'{name} still in the graph'


def wait_named(lab, drive, *names):
    """Until the drive's graph names these nodes (endpoints come before names)."""
    assert lab.spin_until(lambda: set(names) <= set(drive.get_node_names()), 5.0)
    lab.spin_for(0.3)


def test_allow_list_names():
    acl = AllowList(['operator', '/lab2/script'])
    assert acl.allows('/operator') and acl.allows('/lab/operator')
    assert acl.allows('/lab2/script') and not acl.allows('/script')
    assert not acl.allows('/intruder') and not acl.allows('/_NODE_NAME_UNKNOWN_')
    assert AllowList(['*']).allows('/anyone') and not AllowList([]).allows('/operator')
    with pytest.raises(ConfigError, match='allowed_commanders'):
        AllowList(['oper ator'])


def test_unlisted_node_is_ignored_and_counted_the_operator_obeyed(lab):
    drive = lab.add(ServoDriveNode, params=LAB_ACL)
    intruder = Commander(lab, 'intruder')
    access = []
    intruder.node.create_subscription(DiagnosticArray, 'drive/access', access.append, 10)
    wait_named(lab, drive, 'intruder')
    response = intruder.enable(True)
    assert not response.success and 'allowed_commanders' in response.message
    assert not drive.controller.enabled
    intruder.command(1.0, drive)
    assert drive.controller.target == 0.0 and drive.controller.accepted == 0
    assert drive.access.acl.refused['/intruder'] == 2
    # visible to anyone on the graph: the per-sender count on drive/access
    assert lab.spin_until(lambda: access and access[-1].status[0].values, 3.0)
    assert {kv.key: kv.value for kv in access[-1].status[0].values} == {'/intruder': '2'}

    operator = Commander(lab, 'operator')
    wait_named(lab, drive, 'operator')
    # while an unlisted node is on the command path no command can be attributed: none obeyed
    assert not operator.enable(True).success
    intruder.leave()
    assert operator.enable(True).success and drive.controller.enabled
    operator.command(2.0, drive)
    assert drive.controller.target == 2.0 and drive.controller.accepted == 1
    assert drive.access.acl.refused['/intruder'] == 3


def test_a_command_to_an_enabled_drive_from_an_unlisted_node_is_ignored(lab):
    drive = lab.add(ServoDriveNode, params={**LAB_ACL, 'enabled_on_start': True})
    intruder = Commander(lab, 'intruder')
    wait_named(lab, drive, 'intruder')
    intruder.command(3.0, drive)
    assert drive.controller.enabled and drive.controller.target == 0.0
    assert drive.access.acl.refused == {'/intruder': 1}


def test_estop_is_open_to_every_node_unless_configured(lab):
    drive = lab.add(ServoDriveNode, params=LAB_ACL)
    intruder = Commander(lab, 'intruder')
    wait_named(lab, drive, 'intruder')
    assert lab.call(intruder.estop_cli, Trigger.Request()).success
    assert drive.controller.estopped
    # reset is a command: refused from an unlisted node, the latch holds
    assert not lab.call(intruder.reset_cli, Trigger.Request()).success
    assert drive.controller.estopped


def test_estop_closed_when_configured(lab):
    drive = lab.add(ServoDriveNode, params={**LAB_ACL, 'estop_open_to_all': False})
    intruder = Commander(lab, 'intruder')
    wait_named(lab, drive, 'intruder')
    assert not lab.call(intruder.estop_cli, Trigger.Request()).success
    assert not drive.controller.estopped


def test_the_allow_list_cannot_be_changed_over_the_parameter_service(lab):
    drive = lab.add(ServoDriveNode, params=LAB_ACL)
    intruder = Commander(lab, 'intruder')
    client = intruder.node.create_client(SetParameters, '/servo_drive/set_parameters')
    for name, value in (('allowed_commanders', ['intruder']), ('estop_open_to_all', False)):
        p = Parameter(name, value=value).to_parameter_msg()
        result = lab.call(client, SetParameters.Request(parameters=[p])).results[0]
        assert not result.successful
    assert drive.access.acl.names == ('operator',)
    assert drive.params['estop_open_to_all'] is True


def test_the_default_allow_list_obeys_every_node(lab):
    drive = lab.add(ServoDriveNode)
    anyone = Commander(lab, 'anyone')
    assert anyone.enable(True).success
    anyone.command(1.0, drive)
    assert drive.controller.target == 1.0 and not drive.access.acl.refused


def check_from_another_context(lab, wait: float, name: str = 'check'):
    """check_no_other_drive from a second participant while the lab spins; its exception."""
    import rclpy
    from rclpy.node import Node
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    result = []

    def run():
        try:
            check_no_other_drive(Node(name, context=ctx), wait)
            result.append(None)
        except DomainConflict as exc:
            result.append(exc)

    thread = threading.Thread(target=run)
    try:
        thread.start()
        assert lab.spin_until(lambda: result, wait + 10.0)
    finally:
        thread.join(wait + 10.0)
        rclpy.try_shutdown(context=ctx)
    return result[0]


def test_another_drive_on_the_domain_is_found_and_named(lab):
    assert check_from_another_context(lab, 0.5) is None          # nothing there: no error
    lab.add(ServoDriveNode)
    exc = check_from_another_context(lab, 4.0)
    assert isinstance(exc, DomainConflict)
    assert re.search(r'another drive is on ROS domain \d+: /servo_drive .*--domain-id', str(exc))


def test_a_dead_drive_left_in_the_graph_does_not_count(lab):
    drive = lab.add(ServoDriveNode)
    probe = lab.probe('check')
    states = []
    probe.create_subscription(JointState, 'drive/state', states.append, 10)
    assert lab.spin_until(lambda: states, 5.0)
    drive.close()                   # stops publishing; its endpoints stay, as a killed one's
    assert check_from_another_context(lab, 2.0) is None


def test_an_earlier_claim_wins(lab):
    from drill_twin.nodes.access import claim_name
    first = lab.probe(claim_name())
    exc = check_from_another_context(lab, 4.0, claim_name())
    assert isinstance(exc, DomainConflict) and 'a drive starting up' in str(exc)
    assert first.get_name() in str(exc)


def test_the_servo_drive_executable_refuses_a_second_drive(lab):
    lab.add(ServoDriveNode)
    probe = lab.probe('check')
    states = []
    probe.create_subscription(JointState, 'drive/state', states.append, 10)
    assert lab.spin_until(lambda: states, 5.0)
    run = subprocess.Popen([sys.executable, '-m', 'drill_twin.nodes.servo_drive'],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           env=dict(os.environ))
    try:                                    # the drive here keeps publishing meanwhile
        lab.spin_until(lambda: run.poll() is not None, 60.0)
    finally:
        if run.poll() is None:
            run.kill()
        _, err = run.communicate(timeout=10)
    assert run.returncode == 2, err
    errors = [line for line in err.splitlines() if not line.startswith('[')]
    assert len(errors) == 1 and 'another drive' in errors[0] and '/servo_drive' in errors[0]


def test_the_check_time_comes_from_the_environment(lab, monkeypatch):
    from drill_twin.nodes.access import CHECK_ENV, check_time, claim_name, refuse_second_drive
    lab.probe(claim_name())                         # a drive starting up before us
    monkeypatch.setenv(CHECK_ENV, '0')
    refuse_second_drive(lab.context).destroy_node()  # 0: no check
    monkeypatch.setenv(CHECK_ENV, '4')
    with pytest.raises(DomainConflict):
        refuse_second_drive(lab.context)
    monkeypatch.setenv(CHECK_ENV, 'soon')
    with pytest.raises(ConfigError, match=CHECK_ENV):
        check_time()
