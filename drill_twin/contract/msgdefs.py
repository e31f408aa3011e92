"""Embedded ROS 2 Jazzy message definitions and rosbag2-style ``ros2msg`` schema text.

The ``.msg`` files in ``msgdefs/`` are verbatim copies of the Jazzy interface files, so
recordings carry complete definitions without a ROS installation. :func:`schema_text`
reproduces rosbag2's ``LocalMessageDefinitionSource::get_full_text`` (rosbag2_cpp, Jazzy):
the root definition verbatim, then each dependency once (depth first, in sorted order,
spelled ``pkg/Type``), each after ``"\\n" + "=" * 80 + "\\nMSG: pkg/Type\\n"``.
"""
from __future__ import annotations

import functools
from importlib import resources
import re
from typing import Callable, NamedTuple, Optional

from drill_twin.errors import RecordingError

#: The delimiter line rosbag2 places before each dependency (exactly 80 '=' characters).
SEPARATOR = '=' * 80

# RIHS01 type-description hashes (channel metadata ``topic_type_hash``), copied from the
# Jazzy ``share/<pkg>/msg/<Type>.json`` files (``type_hashes[0].hash_string``).
_TYPE_HASHES = {
    'builtin_interfaces/msg/Duration':
        'RIHS01_e8d009f659816f758b75334ee1a9ca5b5c0b859843261f14c7f937349599d93b',
    'builtin_interfaces/msg/Time':
        'RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197',
    'diagnostic_msgs/msg/DiagnosticArray':
        'RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e',
    'diagnostic_msgs/msg/DiagnosticStatus':
        'RIHS01_b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8a7d2724ed47bf0e4',
    'diagnostic_msgs/msg/KeyValue':
        'RIHS01_d68081eaa540288c5440753baecef0c4e16e81a5f78ad68902ded5100413bb42',
    'geometry_msgs/msg/Point':
        'RIHS01_6963084842a9b04494d6b2941d11444708d892da2f4b09843b9c43f42a7f6881',
    'geometry_msgs/msg/PointStamped':
        'RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897',
    'geometry_msgs/msg/Pose':
        'RIHS01_d501954e9476cea2996984e812054b68026ae0bfae789d9a10b23daf35cc90fa',
    'geometry_msgs/msg/PoseStamped':
        'RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8',
    'geometry_msgs/msg/Quaternion':
        'RIHS01_8a765f66778c8ff7c8ab94afcc590a2ed5325a1d9a076ffff38fbce36f458684',
    'geometry_msgs/msg/Vector3':
        'RIHS01_cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a2a1f37f7dbb0765d',
    'geometry_msgs/msg/Vector3Stamped':
        'RIHS01_d4829622288cbb443886e7ea94ea5671a3b1be6bab4ad04224432a65f7d7887a',
    'geometry_msgs/msg/Wrench':
        'RIHS01_018e8519d57c16adbe97c9fe1460ef21fec7e31bc541de3d653a35895677ce52',
    'geometry_msgs/msg/WrenchStamped':
        'RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77',
    'rosgraph_msgs/msg/Clock':
        'RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564',
    'sensor_msgs/msg/Imu':
        'RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b',
    'sensor_msgs/msg/JointState':
        'RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e',
    'std_msgs/msg/Float64':
        'RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a',
    'std_msgs/msg/Float64MultiArray':
        'RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f',
    'std_msgs/msg/Header':
        'RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01',
    'std_msgs/msg/MultiArrayDimension':
        'RIHS01_5e773a60a4c7fc8a54985f307c7837aa2994252a126c301957a24e31282c9cbe',
    'std_msgs/msg/MultiArrayLayout':
        'RIHS01_4c66e6f78e740ac103a94cf63259f968e48c617e7699e829b63c21a5cb50dac6',
}

# Same pattern as rosbag2_cpp's MSG_FIELD_TYPE_REGEX: the first token of each line that does
# not start with '#' (comments) is a field or constant type.
_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string'))
_ARRAY_RE = re.compile(r'^([^\[]+)(?:\[(<=)?(\d*)\])?$')
_NAME_RE = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/(?:msg/)?([a-zA-Z][a-zA-Z0-9_]*)$')


def type_names() -> tuple[str, ...]:
    """Return the supported message types, spelled ``pkg/msg/Type``, sorted."""
    return tuple(sorted(_TYPE_HASHES))


def normalize_type_name(type_name: str) -> str:
    """Return ``pkg/msg/Type`` for ``pkg/msg/Type`` or ``pkg/Type``.

    Raises
    ------
    RecordingError
        If the name is malformed or the type is not embedded.
    """
    match = _NAME_RE.match(type_name) if isinstance(type_name, str) else None
    if match is None:
        raise RecordingError(f"message type {type_name!r} is not of the form 'pkg/msg/Type'")
    full = f'{match.group(1)}/msg/{match.group(2)}'
    if full not in _TYPE_HASHES:
        raise RecordingError(f'message type {type_name!r} has no embedded definition; '
                             f"supported types: {', '.join(type_names())}")
    return full


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    """Return the verbatim ``.msg`` text of one type (no dependencies)."""
    full = normalize_type_name(type_name)
    pkg, _, name = full.split('/')
    res = resources.files('drill_twin.contract').joinpath('msgdefs', f'{pkg}__{name}.msg')
    # read_bytes, not read_text: keep the file byte-exact (no newline translation).
    return res.read_bytes().decode('utf-8')


def _dependencies(text: str, package: str) -> list[str]:
    """Return the sorted ``pkg/Type`` names of the non-primitive field types in ``text``."""
    return sorted({t if '/' in t else f'{package}/{t}'
                   for t in _FIELD_TYPE_RE.findall(text) if t not in _PRIMITIVES})


@functools.lru_cache(maxsize=None)
def schema_text(type_name: str) -> str:
    """Return the complete ``ros2msg`` schema text of an embedded type, as rosbag2 writes it.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type`` (or ``pkg/Type``), one of :func:`type_names`.
    """
    return full_text(normalize_type_name(type_name), msg_text)


def full_text(type_name: str, lookup: Callable[[str], Optional[str]]) -> Optional[str]:
    """The ``ros2msg`` schema text of ``type_name`` built from the ``.msg`` texts of ``lookup``.

    The layout of :func:`schema_text` for any source of definitions (the live recorder's
    installed ``share/<pkg>/msg`` files for types that are not embedded).

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Type``.
    lookup : callable
        ``lookup('pkg/msg/Type')`` -> the verbatim ``.msg`` text, or None if unknown.

    Returns
    -------
    str or None
        None if any definition is missing.
    """
    seen: set[str] = set()

    def append_recursive(name: str, depth: int) -> Optional[str]:
        if depth <= 0:
            raise RecordingError(f'message definition of {type_name} nests too deeply')
        text = lookup(name if name.count('/') == 2 else name.replace('/', '/msg/', 1))
        if text is None:
            return None
        result = text
        for dep in _dependencies(text, name.split('/')[0]):
            if dep not in seen:
                seen.add(dep)
                sub = append_recursive(dep, depth - 1)
                if sub is None:
                    return None
                result += f'\n{SEPARATOR}\nMSG: {dep}\n' + sub
        return result

    return append_recursive(type_name, 50)


def type_hash(type_name: str) -> str:
    """Return the RIHS01 type-description hash of ``type_name`` (e.g. ``'RIHS01_7d9a…'``)."""
    return _TYPE_HASHES[normalize_type_name(type_name)]


class FieldDef(NamedTuple):
    """One field of a message definition (constants are not fields)."""

    name: str
    #: A primitive type name (``'float64'``, ``'string'``...) or ``'pkg/msg/Type'``.
    type: str
    #: True for ``T[]``, ``T[N]`` and ``T[<=N]``.
    is_array: bool
    #: N for ``T[N]`` (fixed) and ``T[<=N]`` (bounded); None otherwise.
    array_size: Optional[int]

    @property
    def is_primitive(self) -> bool:
        """True unless the field is a nested message."""
        return '/' not in self.type


@functools.lru_cache(maxsize=None)
def message_fields(type_name: str) -> tuple[FieldDef, ...]:
    """Return the fields of ``type_name`` in declaration order (constants skipped).

    Nested types are returned as ``pkg/msg/Type``; bounded strings (``string<=N``) as
    ``'string'``. Only the subset of the ``.msg`` grammar used by the embedded definitions
    is supported (no ``#`` inside string defaults).
    """
    full = normalize_type_name(type_name)
    package = full.split('/')[0]
    fields = []
    for line in msg_text(full).splitlines():
        tokens = line.split('#', 1)[0].split()
        if len(tokens) < 2 or '=' in tokens[1] or (len(tokens) > 2 and tokens[2][0] == '='):
            continue  # blank, comment or constant ('byte OK=0', 'int32 X = 1')
        match = _ARRAY_RE.match(tokens[0])
        if match is None:
            raise RecordingError(f'cannot parse field line {line!r} of {full}')
        base, _bounded, size = match.groups()
        is_array = '[' in tokens[0]
        base = base.split('<=')[0]
        if base in _PRIMITIVES or base == 'wstring':
            resolved = base
        else:
            pkg, _, name = base.rpartition('/')
            resolved = f'{pkg or package}/msg/{name}'
        fields.append(FieldDef(tokens[1], resolved, is_array, int(size) if size else None))
    return tuple(fields)
