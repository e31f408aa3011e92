"""Recordings of the fault cases: what a file holds, the comparison with the probe, damage."""
from __future__ import annotations

from array import array
from bisect import bisect_left
from pathlib import Path
import random
import struct
from typing import TYPE_CHECKING, Optional
import warnings

from drill_twin.contract.units import NS_PER_S as NS

if TYPE_CHECKING:
    from fault.probe import Probe

#: a topic joined but never recorded is compared from this long after the join, s
JOIN_ALLOWANCE_S = 1.0


def read_recording(path: Path) -> tuple[dict[str, tuple[array, array]], list[str]]:
    """topic -> (log times, publish times) of every readable message; warnings."""
    from drill_twin.recording.reader import iter_raw
    out: dict[str, tuple[array, array]] = {}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        for topic, _t, log_ns, pub_ns, _d, _m in iter_raw(path):
            entry = out.get(topic)
            if entry is None:
                entry = out[topic] = (array('q'), array('q'))
            entry[0].append(log_ns)
            entry[1].append(pub_ns)
    return out, [str(w.message) for w in caught]


def compare(probe: Probe, recorded: dict, topics: list[str], t_end_ns: int,
            joined: dict[str, int]) -> dict:
    """Messages the probe received before ``t_end_ns`` vs the recording, per topic.

    The span of a topic starts at its first recorded message (the recorder joins topics
    as it discovers them); a topic the recorder joined (``joined``: topic -> time of its
    'recording ...' log line) without recording anything is compared from
    ``JOIN_ALLOWANCE_S`` after the join. A message is identified by its publisher source
    time. For the first lost message of a topic, ``where`` gives its publish time after
    the span start and the recorder's receive-time gap around it (s).
    """
    per_topic, lost_recv, where = {}, [], {}
    for topic in topics:
        rec = recorded.get(topic) or (array('q'), array('q'))
        log = probe.logs[topic]
        n = log.index_after(t_end_ns)
        if rec[1]:
            start = min(rec[1])
        elif topic in joined:
            start = joined[topic] + int(JOIN_ALLOWANCE_S * NS)
        else:
            per_topic[topic] = (0, 0, 0)
            continue
        rec_pub = set(rec[1])
        in_span = lost = 0
        for i in range(n):
            s = log.src[i]
            if s < start:
                continue
            in_span += 1
            if s not in rec_pub:
                lost += 1
                lost_recv.append(log.recv[i])
                if lost == 1:
                    pubs = sorted(zip(rec[1], rec[0]))
                    j = bisect_left(pubs, (s, 0))
                    stall = (pubs[j][1] - pubs[j - 1][1]) / NS if 0 < j < len(pubs) else None
                    where[topic] = ((s - start) / NS, stall)
        per_topic[topic] = (in_span, in_span - lost, lost)
    return {'topics': per_topic, 'received': sum(v[0] for v in per_topic.values()),
            'matched': sum(v[1] for v in per_topic.values()),
            'lost': sum(v[2] for v in per_topic.values()),
            'oldest_lost_ns': min(lost_recv) if lost_recv else None,
            'newest_lost_ns': max(lost_recv) if lost_recv else None, 'where': where}


def recording_info(path: Path) -> tuple[Optional[dict], str]:
    from drill_twin.errors import RecordingError
    from drill_twin.recording.summary import summary
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            return summary(path), ''
    except (RecordingError, OSError) as exc:
        return None, str(exc)


def damaged_variants(src: Path, out_dir: Path, quick: bool,
                     killed_file: Optional[Path]) -> list[tuple[str, Path]]:
    """Damaged copies of ``src`` in ``out_dir`` (truncated, bytes flipped): (label, path).

    The unfinished file of a SIGKILLed recorder (``killed_file``) is added as it is.
    """
    data = src.read_bytes()
    n = len(data)
    out_dir.mkdir(exist_ok=True)
    out = []
    cuts = ([0, 20, n // 2, n - 1] if quick else
            [0, 8, 20, n // 10, n // 3, n // 2, 3 * n // 4, 9 * n // 10, n - 100, n - 1])
    for c in cuts:
        p = out_dir / f'trunc_{c}.mcap'
        p.write_bytes(data[:c])
        out.append((f'truncated at {c} B ({100 * c / n:.0f} %)', p))
    rng = random.Random(5)

    def flipped(label: str, name: str, positions: list[int]) -> None:
        buf = bytearray(data)
        for pos in positions:
            buf[pos] ^= 0xFF
        p = out_dir / name
        p.write_bytes(bytes(buf))
        out.append((label, p))
    tail = max(64, n // 50)
    flipped('64 bytes flipped in the chunks', 'flip_chunks.mcap',
            [rng.randrange(n // 5, 4 * n // 5) for _ in range(64)])
    flipped('16 bytes flipped in the summary', 'flip_summary.mcap',
            [rng.randrange(n - tail, n - 40) for _ in range(16)])
    flipped('header length field flipped', 'flip_header.mcap', [15])
    if not quick:
        flipped('footer magic flipped', 'flip_footer.mcap', [n - 3])
        flipped('first chunk length flipped', 'flip_chunk_length.mcap',
                [first_chunk_offset(data) + 8])
        flipped('1 byte flipped mid-file', 'flip_one.mcap', [n // 2])
    if killed_file is not None and killed_file.exists():
        out.append(('unfinished (SIGKILLed recorder, a)', killed_file))
    return out


def first_chunk_offset(data: bytes) -> int:
    """Byte offset of the first Chunk record of an MCAP file (8 if there is none)."""
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from('<BQ', data, pos)
        if op == 0x06:
            return pos
        pos += 9 + length
    return 8
