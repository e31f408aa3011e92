"""``python bench/fault/recover_copy.py IN OUT``: ``recover()`` IN into OUT, print one line.

Exit 0 with ``recovered N messages ...`` and the copy's summary, or 2 with ``error: ...``
(a :class:`~drill_twin.errors.RecordingError`); run in a child process by the fault cases.
"""
import sys
import warnings

from drill_twin.errors import RecordingError
from drill_twin.recording.recover import recover
from drill_twin.recording.summary import summary

with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter('always')
    try:
        n = recover(sys.argv[1], sys.argv[2], overwrite=True)
    except RecordingError as exc:
        print(f'error: {exc}')
        sys.exit(2)
s = summary(sys.argv[2])
print(f'recovered {n} messages ({len(w)} warning(s)); copy indexed={s["indexed"]}, '
      f'{s["message_count"]} messages, {s["duration_s"]:.2f} s')
