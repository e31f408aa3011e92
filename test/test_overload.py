"""Loss accounting of the recorder: messages it missed are counted per topic and recorded.

A recorder that cannot keep up (here: not spun while a burst arrives, with a short queue)
must say how many messages it missed, in the recording (the ``drill_twin.loss`` metadata
record read by ``summary``), in ``analyze``'s report and in its own counters; a recorder
that kept up reports 0.
"""
from __future__ import annotations

import os
import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64

from conftest import spin_for, spin_until
from drill_twin.analysis.report import loss_line
from drill_twin.nodes.recorder import RecorderNode
from drill_twin.recording.reader import iter_messages
from drill_twin.recording.summary import recorded_loss, summary

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
TOPIC = '/t/loss'


@pytest.fixture
def setup(ros_context, tmp_path):
    ex = SingleThreadedExecutor(context=ros_context)
    rec = RecorderNode(f'recorder_{os.getpid()}_{time.monotonic_ns() % 10**9}',
                       context=ros_context, parameter_overrides=[
                           Parameter('output', value=str(tmp_path / 'loss.mcap')),
                           Parameter('discovery_period', value=0.1),
                           Parameter('queue_depth', value=5),
                           Parameter('topics', Parameter.Type.STRING_ARRAY, [TOPIC])])
    node = rclpy.create_node(f'pub_{os.getpid()}', context=ros_context)
    pub = node.create_publisher(Float64, TOPIC, QOS)
    ex.add_node(rec)
    ex.add_node(node)
    assert spin_until(ex, lambda: TOPIC in rec.recorded_topics
                      and pub.get_subscription_count() >= 1, 10.0)
    spin_for(ex, 0.3)
    yield ex, rec, pub, tmp_path / 'loss.mcap'
    rec.destroy_node()
    node.destroy_node()
    ex.shutdown(timeout_sec=1.0)


def publish_paced(ex, pub, n: int, start: int = 0) -> None:
    for i in range(start, start + n):
        pub.publish(Float64(data=float(i)))
        if i % 5 == 4:
            spin_for(ex, 0.0)
            spin_for(ex, 0.002)


def test_missed_messages_are_counted_and_recorded(setup):
    ex, rec, pub, path = setup
    publish_paced(ex, pub, 50)
    for i in range(50, 2050):              # a burst the recorder is not spun for
        pub.publish(Float64(data=float(i)))
    publish_paced(ex, pub, 50, 2050)
    spin_for(ex, 0.5)
    received = rec.message_counts[TOPIC]
    assert received < 2100
    # the last message came, so every miss is inside the sequence: counted exactly
    lost = rec.lost_counts[TOPIC]
    assert lost == 2100 - received, (received, lost)
    rec.close()
    values = [msg.data for *_, msg in iter_messages(path)]
    assert len(values) == received and values[-1] == 2099.0
    loss = summary(path)['loss']
    assert loss[TOPIC] == {'received': received, 'lost': lost, 'publishers': 1}
    line = loss_line({'label': 'run', 'loss': recorded_loss(path)})
    assert line.startswith(f'run: LOST {lost} of 2100 messages') and TOPIC in line


def test_a_recorder_that_keeps_up_reports_zero(setup):
    ex, rec, pub, path = setup
    publish_paced(ex, pub, 300)
    spin_for(ex, 0.5)
    received = rec.message_counts[TOPIC]
    rec.close()
    loss = summary(path)['loss']
    # a paced stream on an idle machine arrives whole; whatever did not arrive is counted
    assert loss[TOPIC]['received'] == received
    assert loss[TOPIC]['received'] + loss[TOPIC]['lost'] == 300
    if received == 300:
        assert loss_line({'label': 'run', 'loss': recorded_loss(path)}).startswith(
            'run: 0 messages lost')
