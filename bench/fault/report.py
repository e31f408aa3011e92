"""The result rows of a fault-injection run and the table that ends it."""
from __future__ import annotations

import textwrap
from typing import Optional

from drill_twin.contract.units import NS_PER_S as NS


class Row:
    """One check: case letter, fault, expected bound, measured value, PASS/FAIL, a note."""

    def __init__(self, case: str, fault: str, bound: str, measured: str, ok: bool,
                 note: str = ''):
        self.case, self.fault, self.bound, self.measured = case, fault, bound, measured
        self.ok, self.note = ok, note


def fmt_s(ns: Optional[float]) -> str:
    """A duration in ns as seconds with three decimals, '-' for None."""
    return '-' if ns is None else f'{ns / NS:.3f} s'


def print_row(row: Row) -> None:
    """The one line printed as a check is made."""
    mark = 'PASS' if row.ok else 'FAIL'
    print(f'  -> [{mark}] {row.fault}: {row.measured}' + (f' ({row.note})' if row.note
                                                          else ''))


def print_table(rows: list[Row], wall: float, quick: bool) -> None:
    """The final table: fault, expected bound, measured, PASS/FAIL, notes of failures."""
    w = (3, 44, 34, 48)
    print(f'\nfault injection: {len(rows)} checks, {wall:.0f} s'
          f'{" (--quick)" if quick else ""}')
    head = (f'{"":<{w[0]}}{"fault":<{w[1]}}{"expected bound":<{w[2]}}'
            f'{"measured":<{w[3]}}result')
    print(head)
    print('-' * len(head))
    for r in rows:
        meas = textwrap.wrap(r.measured, w[3] - 2) or ['']
        bound = textwrap.wrap(r.bound, w[2] - 2) or ['']
        fault = textwrap.wrap(r.fault, w[1] - 2) or ['']
        n = max(len(meas), len(bound), len(fault))
        for i in range(n):
            cells = [r.case if i == 0 else '', fault[i] if i < len(fault) else '',
                     bound[i] if i < len(bound) else '', meas[i] if i < len(meas) else '']
            tail = ('PASS' if r.ok else 'FAIL') if i == 0 else ''
            print(f'{cells[0]:<{w[0]}}{cells[1]:<{w[1]}}{cells[2]:<{w[2]}}'
                  f'{cells[3]:<{w[3]}}{tail}')
        if r.note and not r.ok:
            for ln in textwrap.wrap(f'note: {r.note}', sum(w) - w[0]):
                print(f'{"":<{w[0]}}{ln}')
    failed = [r for r in rows if not r.ok]
    print(f'{len(rows) - len(failed)} PASS, {len(failed)} FAIL')
