"""Flow control of ``drill-twin lab --replay``: the replay holds while a consumer is behind.

A replay has no real-time duty, so the lab's replay thread holds (``/clock`` stops with it,
:meth:`drill_twin.recording.replay.Replayer.flow_control`) while

* the recorder has not taken its share of the shallowest reader queue
  (:func:`drill_twin.cli.replay.replay_flow_control`): the recorder node of the lab's own
  process (``--processes single``), or the recorder child (``--processes multi``), which
  then prints ``PROGRESS {json}`` -- the messages it has written and counted lost per
  topic, and its ``queue_depth`` -- every :data:`PROGRESS_S` s while they change
  (:func:`report_progress`); :class:`RecorderProgress` offers those figures as the
  in-process recorder offers its own;
* or a model node of the lab's process (the twin) lags the replayed clock by more than
  :data:`MODEL_HOLD_S` (it resumes once the lag is below half of that): without it, a twin
  that the replay thread starves of its process's GIL skips backlogs and drops late
  measurements while a recorder in its own process keeps up.
"""
from __future__ import annotations

import json
import threading

#: the recorder child's PROGRESS period, s: the replay's view of the recorder's backlog is at
#: most this old (plus the pipe), so a replay at rate 2 of 1 kHz topics overestimates it
#: by ~10 messages per topic, against a hold bound of 40
PROGRESS_S = 0.005
#: the replay holds while a model node lags the replayed clock by more than this, s (the
#: twin skips a backlog beyond its max_backlog, 1 s; a block is 20 ms)
MODEL_HOLD_S = 0.25


class RecorderProgress:
    """The recorder child as the replay's flow control reads an in-process recorder:
    ``message_counts``, ``lost_counts`` and ``params.values['queue_depth']``, from its last
    ``PROGRESS`` line (at most :data:`PROGRESS_S` s old: the backlog is overestimated by
    what it took since, so the replay holds early, never late)."""

    class _Params:
        def __init__(self, progress: dict) -> None:
            self.values = {'queue_depth': int(progress['queue_depth'])}

    def __init__(self, child) -> None:
        self._child = child  # a lab_procs.Child: its reader thread keeps .progress current
        self.params = self._Params(child.progress)

    @property
    def message_counts(self) -> dict[str, int]:
        return self._child.progress.get('counts', {})

    @property
    def lost_counts(self) -> dict[str, int]:
        return self._child.progress.get('lost', {})


def report_progress(recorder, stop: threading.Event, tell) -> None:
    """``tell('PROGRESS {counts, lost, queue_depth}')`` every :data:`PROGRESS_S` s while
    the figures change, until ``stop`` is set (the recorder closes)."""
    depth = int(recorder.params.values['queue_depth'])
    last = None
    while True:
        try:
            now = (dict(recorder.message_counts), recorder.lost_counts)
        except RuntimeError:  # a topic joined during the copy: the next look
            now = last
        if now is not None and now != last:
            tell('PROGRESS ' + json.dumps({'counts': now[0], 'lost': now[1],
                                           'queue_depth': depth}))
            last = now
        if stop.wait(PROGRESS_S):
            return


def model_lag_s(models) -> float:
    """The most any of ``models`` (model nodes: ``model_time_ns``, their clock) lags its
    node clock, s (0 before a node started)."""
    worst = 0.0
    for node in models:
        model = node.model_time_ns
        if model is not None:
            worst = max(worst, (node.get_clock().now().nanoseconds - model) * 1e-9)
    return worst


def hold_replay(replayer, recorder, models=()) -> int:
    """Flow control of a lab replay (module docstring): hold while ``recorder`` (a
    RecorderNode or :class:`RecorderProgress`) is behind, or one of ``models`` lags by more
    than :data:`MODEL_HOLD_S`; returns the bound, in messages."""
    from drill_twin.cli.replay import recorder_backlog, replay_flow_control
    bound = replay_flow_control(replayer, recorder)  # the recorder's bound, and its backlog
    behind = recorder_backlog(recorder, replayer)
    if models:  # the same bound: a lag of MODEL_HOLD_S counts as a full backlog
        replayer.flow_control(
            lambda: max(behind(), int(bound * model_lag_s(models) / MODEL_HOLD_S)), bound)
    return bound
