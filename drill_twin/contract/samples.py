"""The ``/rig/samples`` block (std_msgs/Float64MultiArray) as ROS-free NumPy.

One block per rig tick: ``layout.dim = [samples, columns]``, ``dim[1].label`` lists the
columns comma-separated: ``t_sec, t_nsec`` (the sample time split into integer seconds
and nanoseconds, exact in float64) then every model output of ``physics.OUT_NAMES`` in
SI units; row-major data. Readers find columns by label, so their order may change.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from drill_twin.contract.stamps import join_ns_array
from drill_twin.contract.units import NS_PER_S
from drill_twin.model.physics import OUT_NAMES

#: column labels of /rig/samples (dim[1].label, comma-separated)
SAMPLE_COLUMNS = ('t_sec', 't_nsec') + OUT_NAMES
SAMPLE_LABEL = ','.join(SAMPLE_COLUMNS)
#: a dimension of the layout: (label, size, stride)
Dim = tuple[str, int, int]


def pack_samples(t_ns: np.ndarray, data: np.ndarray) -> tuple[np.ndarray, list[Dim]]:
    """Sample times (int64 ns, (n,)) and outputs ((n, len(OUT_NAMES))) -> (flat data, dims).

    >>> flat, dims = pack_samples(np.array([1_500_000_000]), np.zeros((1, len(OUT_NAMES))))
    >>> flat[:2].tolist(), dims[0]
    ([1.0, 500000000.0], ('samples', 1, 21))
    """
    t = np.asarray(t_ns, dtype=np.int64)
    n, cols = len(t), len(SAMPLE_COLUMNS)
    block = np.empty((n, cols))
    block[:, 0] = t // NS_PER_S
    block[:, 1] = t % NS_PER_S
    block[:, 2:] = data
    return block.ravel(), [('samples', n, n * cols), (SAMPLE_LABEL, cols, cols)]


def read_columns(dims: Sequence[Dim], data_offset: int, data: np.ndarray,
                 names: Sequence[str] = SAMPLE_COLUMNS) -> np.ndarray:
    """The ``names`` columns of a block, (n, len(names)) float64.

    Raises
    ------
    ValueError
        Not two dimensions, a named column missing, or fewer values than the layout says.
    """
    if len(dims) != 2:
        raise ValueError(f'/rig/samples layout has {len(dims)} dimensions, expected 2')
    n, cols = int(dims[0][1]), int(dims[1][1])
    labels = dims[1][0].split(',')
    block = np.asarray(data, dtype=np.float64)[data_offset:data_offset + n * cols]
    block = block.reshape(n, cols)
    if tuple(labels) == tuple(names):
        return block
    try:
        return block[:, [labels.index(c) for c in names]]
    except ValueError:
        raise ValueError(f'/rig/samples columns {labels} lack some of {tuple(names)}'
                         ) from None


def parse_samples(dims: Sequence[Dim], data_offset: int, data: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A block -> (sample times, int64 ns (n,); outputs (n, len(OUT_NAMES)), C order)."""
    block = read_columns(dims, data_offset, data)
    t_ns = join_ns_array(block[:, 0].astype(np.int64), block[:, 1].astype(np.int64))
    return t_ns, np.ascontiguousarray(block[:, 2:])
