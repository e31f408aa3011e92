"""What the recording modules share: MCAP framing constants and the partial-read warning."""
from __future__ import annotations

import os
from typing import Union
import warnings

PathLike = Union[str, 'os.PathLike[str]']
#: The MCAP magic bytes that open and close a file.
MAGIC = b'\x89MCAP0\r\n'
#: Footer record: opcode, length, summary_start, summary_offset_start, crc (bytes).
FOOTER_LEN = 1 + 8 + 20
#: Framing of one Message record: opcode, length, channel, sequence, two times (bytes).
MSG_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
#: rosbag2 bag metadata version written (the version whose QoS policies are strings).
ROSBAG2_METADATA_VERSION = 9


class RecordingWarning(UserWarning):
    """A recording was read only in part: unfinished (no summary), truncated or damaged."""


def warn_partial(message: str) -> None:
    """Warn with a :class:`RecordingWarning`, attributed to the reader's caller."""
    warnings.warn(RecordingWarning(message), stacklevel=3)
