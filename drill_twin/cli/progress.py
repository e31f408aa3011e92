"""Terminal feedback shared by the subcommands: progress bars and one-line warnings."""
from __future__ import annotations

from contextlib import contextmanager
import sys
from typing import Iterator
import warnings


class ProgressBar:
    """A tqdm bar on stderr, or nothing (disabled, or stderr is not a terminal).

    Parameters
    ----------
    total : float
        Value at completion, in ``unit``.
    desc : str
        Label in front of the bar.
    unit : str
        Unit of ``total`` (``'model-s'``, ``'case'``, ``'%'``).
    disable : bool
        No bar at all (``--no-progress``).
    bar_format : str, optional
        tqdm ``bar_format``.
    """

    def __init__(self, total: float, desc: str, unit: str, disable: bool = False,
                 bar_format: str | None = None):
        self._bar = None
        if not disable and sys.stderr.isatty():
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr,
                             bar_format=bar_format)

    def update_to(self, value: float) -> None:
        """Move the bar to ``value`` (same unit as ``total``)."""
        if self._bar is not None:
            self._bar.update(value - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> 'ProgressBar':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def warnings_as_lines(prog: str) -> Iterator[None]:
    """Show each distinct warning once, as ``<prog>: warning: <message>`` on stderr.

    Once: a damaged file read twice (a summary, then the data) warns twice otherwise.
    """
    seen: set[str] = set()

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = str(message)
        if text not in seen:
            seen.add(text)
            print(f'{prog}: warning: {text}', file=sys.stderr)

    previous = warnings.showwarning
    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = previous
