"""The paper's per-UAV spike tables, for side-by-side comparison in run reports.

Table 4 (case study 1, 15 UAVs, 100 neurons x 1000 steps = 100,000 available spikes) and Table 6
(case study 2, 6 UAVs, 150 neurons x 5000 steps = 750,000 available spikes), as printed. The
utilization column is the paper's: spikes / available spikes, in percent, rounded to 0.1.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperTable:
    """One of the paper's spike tables: ``rows`` are (UAV id, spikes, utilization %)."""

    name: str
    scenario: str
    available_spikes: int
    rows: tuple[tuple[int, int, float], ...]

    def spikes(self, uav: int) -> int | None:
        return next((s for i, s, _ in self.rows if i == uav), None)

    def utilization_pct(self, uav: int) -> float | None:
        return next((u for i, _, u in self.rows if i == uav), None)


TABLE_4 = PaperTable(
    name="Table 4", scenario="deploy15", available_spikes=100_000,
    rows=((1, 6110, 6.1), (2, 7745, 7.7), (3, 3060, 3.1), (4, 1649, 1.7), (5, 1700, 1.7), (6, 2257, 2.3),
          (7, 2266, 2.3), (8, 2154, 2.2), (9, 1328, 1.3), (10, 2572, 2.6), (11, 3258, 3.3), (12, 2670, 2.7),
          (13, 4801, 4.8), (14, 3117, 3.1), (15, 3849, 3.8)),
)

TABLE_6 = PaperTable(
    name="Table 6", scenario="flock6", available_spikes=750_000,
    rows=((1, 33730, 4.5), (2, 73583, 9.8), (3, 31362, 4.2), (4, 39015, 5.2), (5, 26067, 3.5), (6, 23304, 3.1)),
)

BY_SCENARIO: dict[str, PaperTable] = {t.scenario: t for t in (TABLE_4, TABLE_6)}


def for_scenario(name: str) -> PaperTable | None:
    """The paper table for a built-in scenario name (``deploy15``, ``flock6``), else None."""
    return BY_SCENARIO.get(name)
