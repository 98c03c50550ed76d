"""The Rich consoles the command line prints on (results to stdout, errors and warnings to stderr),
and tables that are never cut: they fit the terminal or wrap into column groups."""

from __future__ import annotations

from collections.abc import Sequence

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

console = Console()
err_console = Console(stderr=True)


def make_table(headers: Sequence[str], rows: Sequence[Sequence[str]], columns: Sequence[int],
               title: str | None = None) -> Table:
    """A table of the given columns of ``rows``, right-justified, cells never wrapped or cut."""
    table = Table(title=title)
    for c in columns:
        table.add_column(headers[c], justify="right", no_wrap=True)
    for row in rows:
        table.add_row(*(row[c] for c in columns))
    return table


def natural_width(con: Console, table: Table) -> int:
    """The width ``table`` takes when nothing squeezes it."""
    return Measurement.get(con, con.options.update_width(1 << 16), table).maximum


def column_groups(con: Console, headers: Sequence[str], rows: Sequence[Sequence[str]], width: int,
                  keep: int = 1) -> list[list[int]]:
    """Split the columns into groups whose tables fit ``width``, each led by the first ``keep``
    columns (the row's key); a column wider than ``width`` on its own still gets its own group."""
    lead = list(range(keep))
    groups: list[list[int]] = []
    group = list(lead)
    for c in range(keep, len(headers)):
        if len(group) > keep and natural_width(con, make_table(headers, rows, [*group, c])) > width:
            groups.append(group)
            group = list(lead)
        group.append(c)
    groups.append(group)
    return groups


def print_table(con: Console, headers: Sequence[str], rows: Sequence[Sequence[str]], title: str | None = None,
                keep: int = 1) -> None:
    """Print a table whole: on a terminal too narrow for it in column groups that fit (each repeats
    the first ``keep`` columns); piped or captured at its natural width (no terminal to fit)."""
    full = make_table(headers, rows, range(len(headers)), title)
    need = natural_width(con, full)
    if need <= con.width:
        con.print(full)
    elif not con.is_terminal:
        Console(file=con.file, width=need, no_color=con.no_color, force_terminal=False).print(full)
    else:
        groups = column_groups(con, headers, rows, con.width, keep)
        for i, cols in enumerate(groups):
            con.print(make_table(headers, rows, cols, title if i == 0 else None))
