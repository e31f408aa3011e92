"""Independent jobs shared between this process and one forked child: two cores for the
report's figures (matplotlib holds the GIL, so threads would not help).

The child inherits the analysed arrays copy-on-write (nothing is pickled but the jobs'
results), runs every other job and hands back the results, or its exception, through a
pipe. Without ``os.fork``, on one core, or with one job, the jobs run here in turn.
"""
from __future__ import annotations

import os
import pickle
import sys
import traceback
from typing import Any, Callable, Sequence


def usable_cores() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:      # not on Linux
        return os.cpu_count() or 1


def _child(jobs: Sequence[Callable[[], Any]], fd: int) -> None:
    try:
        try:
            payload = pickle.dumps(('ok', [job() for job in jobs]))
        except BaseException as exc:            # everything goes back to the parent
            try:
                payload = pickle.dumps(('error', exc, traceback.format_exc()))
            except Exception:                   # an exception that does not pickle
                payload = pickle.dumps(('error', None, traceback.format_exc()))
        with os.fdopen(fd, 'wb') as pipe:
            pipe.write(payload)
    finally:
        os._exit(0)     # never back into the caller's code (nor its atexit handlers)


def split_run(jobs: Sequence[Callable[[], Any]], parallel: bool = True) -> list[Any]:
    """The results of ``jobs`` (callables without arguments), in order.

    With ``parallel`` (and ``os.fork``, two usable cores and two jobs or more), the jobs
    at even positions run in a forked child and the others here, at the same time. Call
    it only where no other thread of this process holds a lock the jobs need (the child
    has this thread alone). An exception of a job is raised here, the child's with its
    traceback as a note; a child that dies without an answer raises RuntimeError.
    """
    jobs = list(jobs)
    if not (parallel and len(jobs) > 1 and hasattr(os, 'fork') and usable_cores() > 1):
        return [job() for job in jobs]
    theirs, mine = jobs[0::2], jobs[1::2]
    for stream in (sys.stdout, sys.stderr):     # or the child's exit could write it again
        if stream is not None:
            stream.flush()
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read_fd)
        _child(theirs, write_fd)
    os.close(write_fd)
    try:
        here = [job() for job in mine]
    finally:
        with os.fdopen(read_fd, 'rb') as pipe:
            data = pipe.read()
        _, status = os.waitpid(pid, 0)
    if not data:
        raise RuntimeError(f'the forked worker {pid} ended without an answer '
                           f'(wait status {status})')
    answer = pickle.loads(data)
    if answer[0] == 'error':
        exc = answer[1] or RuntimeError('the forked worker failed')
        exc.add_note(f'in the forked worker {pid}:\n{answer[2]}')
        raise exc
    there = answer[1]
    out: list[Any] = []
    for k in range(len(jobs)):
        out.append(there[k // 2] if k % 2 == 0 else here[k // 2])
    return out
