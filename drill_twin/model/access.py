"""Who may command the drive: an allow-list of node names and the refusals counted per sender.

The names are the ROS graph's node names: ``operator`` matches a node of that name in any
namespace, ``/lab/operator`` only that fully qualified one, ``*`` every node. No ROS here:
:mod:`drill_twin.nodes.access` finds the senders in the graph.

Example
-------
>>> acl = AllowList(['operator'])
>>> acl.allows('/operator'), acl.allows('/intruder')
(True, False)
>>> acl.refuse(['/intruder'], 'drive/command')
'/intruder'
>>> dict(acl.refused)
{'/intruder': 1}
"""
from __future__ import annotations

from collections import Counter
from typing import Iterable

from drill_twin.errors import ConfigError

#: the allow-list entry that admits every node
ANYONE = '*'
#: the graph's name of an endpoint whose node is not (yet) known
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'


class AllowList:
    """Node names allowed to command; refusals counted per sender.

    Parameters
    ----------
    names : iterable of str
        Node names (``name`` in any namespace, ``/ns/name`` exactly) or ``*`` for anyone.
        An empty list admits nobody.
    """

    def __init__(self, names: Iterable[str]):
        self.names = tuple(str(n).strip() for n in names)
        for n in self.names:
            if not n or (n != ANYONE and (n.endswith('/') or ' ' in n)):
                raise ConfigError(f'allowed_commanders entry {n!r} is invalid: expected a '
                                  'node name (operator), a fully qualified one (/ns/operator) '
                                  f'or {ANYONE!r}')
        self.anyone = ANYONE in self.names
        self._full = {n for n in self.names if n.startswith('/')}
        self._bare = {n for n in self.names if not n.startswith('/') and n != ANYONE}
        #: refused commands per sender (fully qualified node name, or several joined by ', ')
        self.refused: Counter[str] = Counter()

    def allows(self, fq_name: str) -> bool:
        """True if the node ``fq_name`` (``/ns/name``) is on the list."""
        if self.anyone:
            return True
        if fq_name.rsplit('/', 1)[-1] == UNKNOWN_NODE:
            return False
        return fq_name in self._full or fq_name.rsplit('/', 1)[-1] in self._bare

    def unlisted(self, senders: Iterable[str]) -> list[str]:
        """The senders not on the list (sorted, duplicates removed)."""
        return sorted({s for s in senders if not self.allows(s)})

    def refuse(self, senders: Iterable[str], what: str) -> str:
        """Count one refused ``what`` against ``senders``; returns the sender's label."""
        label = ', '.join(sorted(set(senders))) or 'an unknown node'
        self.refused[label] += 1
        return label

    @property
    def total_refused(self) -> int:
        """All refused commands so far."""
        return sum(self.refused.values())
