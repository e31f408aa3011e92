"""``drill-twin replay``: republish a recording on its topics, with its timing."""
from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    from drill_twin.cli.options import positive_float
    p = sub.add_parser(
        'replay', help='republish a recording (MCAP or rosbag2 bag directory)',
        description='Republish the recorded topics with their original timing (the ROS '
        'executable `replay` does the same with -p parameters). Pause/resume: call the '
        'service /replay/pause (std_srvs/SetBool). By default the first message goes out '
        'once every subscription the ROS graph shows on a replayed topic is matched (at '
        'most --match-timeout S, then it is logged and the replay begins).')
    p.add_argument('file', metavar='FILE', help='.mcap file or rosbag2 bag directory')
    p.add_argument('--rate', type=positive_float, default=1.0, help='speed factor')
    p.add_argument('--loop', action='store_true', help='start again at the end')
    p.add_argument('--start-offset', type=float, default=0.0, metavar='S',
                   help='skip the first S seconds')
    p.add_argument('--duration', type=positive_float, metavar='S', help='play S seconds')
    p.add_argument('--topics', nargs='+', metavar='TOPIC', help='only these topics')
    p.add_argument('--exclude', nargs='+', default=[], metavar='TOPIC',
                   help='leave these topics out')
    p.add_argument('--remap', nargs='+', default=[], metavar='FROM:=TO',
                   help='publish a topic under another name')
    p.add_argument('--clock', action='store_true',
                   help='publish /clock (for nodes with use_sim_time)')
    p.add_argument('--timing', choices=('log', 'stamp'), default='log',
                   help='schedule by log time (default) or by header stamp')
    p.add_argument('--paused', action='store_true', help='start paused')
    p.add_argument('--match-timeout', type=float, default=5.0, metavar='S',
                   help='longest wait for the subscriptions the graph shows on the topics '
                   'to match before the first message (default 5; 0: begin at once)')
    p.add_argument('-w', '--wait-matching-subscriptions', type=int, default=0, metavar='N',
                   help='also wait (within --match-timeout) for N matched subscriptions '
                   'on every topic')
    p.add_argument('-d', '--delay', type=float, default=0.0, metavar='S',
                   help='sleep S seconds after the waits, before the first message')
    p.add_argument('--no-progress', action='store_true')
    p.set_defaults(func=cmd_replay)


def replay_parameters(args: argparse.Namespace) -> list:
    from rclpy.parameter import Parameter
    params = [Parameter('file', value=str(args.file)),
              Parameter('rate', value=float(args.rate)),
              Parameter('loop', value=bool(args.loop)),
              Parameter('start_offset', value=float(args.start_offset)),
              Parameter('duration', value=float(args.duration or 0.0)),
              Parameter('clock', value=bool(args.clock)),
              Parameter('timing', value=args.timing),
              Parameter('start_paused', value=bool(args.paused)),
              Parameter('match_timeout', value=float(args.match_timeout)),
              Parameter('wait_subscribers', value=int(args.wait_matching_subscriptions)),
              Parameter('delay', value=float(args.delay))]
    for name in ('topics', 'exclude', 'remap'):
        values = getattr(args, name) or []
        if values:
            params.append(Parameter(name, Parameter.Type.STRING_ARRAY, list(values)))
    return params


#: flow control of a replay into a recorder of the same process (``drill-twin lab --replay``,
#: single process): the replay holds while the recorder has not taken this share of the
#: shallowest reader queue on a replayed topic (the twin's /drive/state, STATE_QOS; the
#: recorder's queue_depth) -- the executor that feeds the recorder feeds the twin and the
#: analysis in the same order
BACKLOG_SHARE = 0.8


def recorder_backlog(recorder, replayer):
    """``backlog()``: the most messages on one replayed topic that the replay published
    and the in-process ``recorder`` has neither written nor counted lost."""
    published = replayer.stats.published
    last = [0]

    def backlog() -> int:
        try:
            counts, lost = recorder.message_counts, recorder.lost_counts
        except RuntimeError:      # the recorder joined a topic during the look: next time
            return last[0]
        last[0] = max((n - counts.get(t, 0) - lost.get(t, 0) for t, n in published.items()),
                      default=0)
        return last[0]
    return backlog


def replay_flow_control(replayer, recorder) -> int:
    """The replay holds while the in-process ``recorder`` lags (:data:`BACKLOG_SHARE`);
    returns the bound in messages."""
    from drill_twin.nodes.qos import STATE_QOS
    bound = max(1, int(BACKLOG_SHARE * min(STATE_QOS.depth,
                                           recorder.params.values['queue_depth'])))
    replayer.flow_control(recorder_backlog(recorder, replayer), bound)
    return bound


def replay_figures(replayer, requested: float) -> dict:
    """What an end-of-run summary says of a replay: counts, lateness, rates, holds."""
    st = replayer.stats
    return {'replayed': dict(st.published), 'lateness': st.lateness_summary(),
            'replay_rate': {'requested': float(requested), 'effective': st.effective_rate,
                            'flow_control': replayer.flow_controlled, 'holds': st.holds,
                            'held_s': st.held_s, 'stalls': st.stalls,
                            'max_backlog': st.max_backlog}}


def rate_line(r: dict) -> str:
    """``rate 2 requested, 1.42 effective (flow control: 812 holds, 6.1 s)``."""
    eff = r['effective']
    text = f'rate {r["requested"]:g} requested, ' + (
        f'{eff:.3g} effective' if eff == eff else 'effective rate unknown')
    if r.get('flow_control'):
        text += (f' (flow control: {r["holds"]} holds, {r["held_s"]:.1f} s'
                 + (f', {r["stalls"]} stalls' if r['stalls'] else '') + ')')
    return text


def cmd_replay(args: argparse.Namespace) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from drill_twin.cli.progress import ProgressBar, warnings_as_lines
    from drill_twin.nodes.runtime import (close_nodes, make_executor, prepare_middleware,
                                          spin_until)
    from drill_twin.nodes.replay import ReplayNode
    with warnings_as_lines('drill-twin replay'):
        prepare_middleware()  # as every executable: stale shm cleaned, 2 s lease profile
        context = rclpy.Context()
        rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = executor = None
        try:
            node = ReplayNode(context=context, parameter_overrides=replay_parameters(args))
            executor = make_executor('events', context=context)
            executor.add_node(node)
            node.start()
            with ProgressBar(100, 'replay', '%', disable=args.no_progress) as bar:
                def finished() -> bool:
                    bar.update_to(int(100 * node.replayer.progress))
                    return node.finished.is_set()
                try:
                    spin_until(executor, finished, slice_s=0.2)
                except KeyboardInterrupt:
                    pass
            stats = node.replayer.stats
            late = stats.lateness_summary()
            print(f'replayed {sum(stats.published.values())} messages on '
                  f'{len(stats.published)} topics in {stats.wall_s:.2f} s '
                  f'({rate_line(replay_figures(node.replayer, args.rate)["replay_rate"])}); '
                  f'schedule lateness median {late["median_ms"]:.3f} ms, '
                  f'p99 {late["p99_ms"]:.2f} ms')
            if node.error:
                raise node.error
            return 0
        finally:
            close_nodes([node] if node else [], executor)
            rclpy.try_shutdown(context=context)
