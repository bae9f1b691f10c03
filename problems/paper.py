"""The published results of the OHIO paper, to print beside ours.

Schmidt, Gammelli, Harrison, Pavone and Rodrigues, "Offline Hierarchical Reinforcement
Learning via Inverse Optimization", ICLR 2025. Every figure is the paper's mean ± std as
printed. Each table is a mapping ``(row, column) -> PaperCell`` whose row and column
labels are the ones our domain tables use, so a table looks its reference up with
``TABLE5.get((row, column))``; a cell the paper leaves empty ("–") is absent.

Normalisations, as the paper states them:

- Table 1 (Reacher, BC): 100 × return / the dataset's own (expert) return.
- Tables 2 and 3 (robosuite, IQL): 100 × return / the online-RL agent's return.
- The Door expert-data table (robosuite, BC / IQL): the same.
- Table 4 (vehicle routing): 100 × profit / the MPC oracle's profit. The printed behaviour
  scores and the appendix's raw INF returns (NYC 57.25k, Shenzhen 60.9k) imply an oracle
  of about 58,100 (NYC) and 67,000 (Shenzhen): a 6-step receding-horizon oracle, not one
  planning to the episode end, which would push every score down.
- Table 5 (supply chain): 100 × return / the MPC-Oracle's return.

Column mapping for Table 1: the paper's HR row inverts with the true linearised dynamics
and its E2E rows with a learned A(x), B(x) model, so the HR row's OHIO figures sit under
our true-model columns (``"numerical"``, ``"analytic"``, ``"regularised analytic"``) and
the E2E rows' under the learned-model columns (``"numerical (learned)"`` …).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

__all__ = [
    "PaperCell",
    "TABLE1",
    "TABLE2",
    "TABLE3",
    "TABLE_DOOR_EXPERT",
    "TABLE4",
    "TABLE5",
    "RUNTIME",
    "cell_text",
]


@dataclass(frozen=True)
class PaperCell:
    """One published figure: mean ± std."""

    mean: float
    std: float

    def __str__(self) -> str:
        # Python's shortest float text keeps the paper's decimals (93.0, 0.05, 4.54).
        return f"{float(self.mean)} ± {float(self.std)}"


Table = Mapping[tuple[str, str], PaperCell]


def _table(rows: dict[str, dict[str, tuple[float, float]]]) -> Table:
    return MappingProxyType({(r, c): PaperCell(*v) for r, cols in rows.items()
                             for c, v in cols.items()})


def cell_text(table: Table, row: str, column: str, missing: str = "–") -> str:
    """The paper's figure for ``(row, column)`` as text, ``missing`` where it has none."""
    cell = table.get((row, column))
    return missing if cell is None else str(cell)


# --------------------------------------------------------------------------- Table 1
_T1_OHIO = ("numerical", "analytic", "regularised analytic")
_T1_LEARNED = tuple(f"{c} (learned)" for c in _T1_OHIO)


def _t1(columns: tuple[str, ...], *values: tuple[float, float]) -> dict[str, tuple[float, float]]:
    return dict(zip(columns, values, strict=True))


#: Reacher (hard), BC, normalised to the dataset's own return.
TABLE1 = _table({
    "HR": _t1((*_T1_OHIO, "Observed State", "End-to-End"),
              (97.1, 10.2), (98.2, 3.2), (97.1, 10.2), (0.05, 0.0), (95.4, 14.2)),
    "E2E": _t1((*_T1_LEARNED, "Observed State", "End-to-End"),
               (99.2, 15.0), (94.8, 22.0), (95.4, 23.4), (0.04, 0.0), (99.3, 16.0)),
    "E2E-10C": _t1(_T1_LEARNED, (95.3, 24.5), (91.8, 27.1), (94.6, 25.3)),
    "E2E-10S": _t1(_T1_LEARNED, (98.4, 17.8), (93.5, 23.5), (93.3, 26.9)),
})

# --------------------------------------------------------------------------- Tables 2, 3
#: robosuite, IQL on the logged data vs OHIO (IQL on recovered goals), by the controller
#: setting at deployment; normalised to online RL.
TABLE2 = _table({
    "original": {"Lift IQL": (88.5, 20.7), "Lift OHIO": (89.6, 19.4),
                 "Door IQL": (91.4, 16.8), "Door OHIO": (94.1, 14.1)},
    "modified stiffness": {"Lift IQL": (86.8, 16.4), "Lift OHIO": (98.9, 4.4),
                           "Door IQL": (18.6, 14.3), "Door OHIO": (92.7, 15.8)},
    "modified damping": {"Lift IQL": (24.1, 11.1), "Lift OHIO": (75.8, 30.5),
                         "Door IQL": (2.9, 2.2), "Door OHIO": (76.7, 28.2)},
})

#: robosuite baselines, normalised to online RL.
TABLE3 = _table({
    "Lift": {"OHIO": (89.6, 19.4), "Observed State": (0.1, 0.0),
             "HRL joint goal": (77.4, 25.4), "HRL reduced goal": (0.02, 0.0)},
    "Door": {"OHIO": (94.1, 14.1), "Observed State": (0.4, 0.1),
             "HRL joint goal": (84.3, 25.8), "HRL reduced goal": (0.07, 0.1)},
    "Door reduced data": {"OHIO": (88.2, 25.4), "HRL joint goal": (72.7, 34.8)},
})

#: robosuite Door on expert data (the appendix): ``"expert"`` 250 episodes of one expert
#: under the original OSC, ``"combined"`` 200 episodes each of three experts under the
#: original, modified-stiffness and modified-damping OSC; HIL is BC on the logged
#: commands, OHIO-IL BC and OHIO-IQL IQL on the recovered goals, HRL a learned high level
#: over a learned low level; normalised to online RL. The expert row has no HRL / OHIO-IQL.
TABLE_DOOR_EXPERT = _table({
    "expert": {"HIL": (57.73, 39.2), "OHIO-IL": (26.44, 37.9)},
    "combined": {"HIL": (29.89, 34.8), "HRL": (64.75, 37.7), "OHIO-IL": (81.85, 33.1),
                 "OHIO-IQL": (91.1, 23.2)},
})

# --------------------------------------------------------------------------- Table 4
_T4_COLUMNS = ("behaviour", "E2E SAC", "E2E BC", "E2E IQL", "E2E CQL",
               "OHIO SAC", "OHIO BC", "OHIO IQL", "OHIO CQL")


def _row9(*values: tuple[float, float]) -> dict[str, tuple[float, float]]:
    return dict(zip(_T4_COLUMNS, values, strict=True))


#: Dynamic vehicle routing, normalised to the MPC oracle. Rows are "<scenario> <policy>".
#: (The paper prints Shenzhen DISP's OHIO SAC as 98.0 although its SAC is trained once
#: per city and the other Shenzhen rows say 95.5; kept as printed.)
TABLE4 = _table({
    "nyc_brooklyn INF": _row9((98.5, 1.7), (-35.2, 8.3), (88.7, 1.5), (48.2, 1.3),
                              (48.1, 1.5), (98.0, 1.9), (97.6, 2.3), (98.1, 2.8), (93.0, 1.7)),
    "nyc_brooklyn DTV": _row9((89.4, 2.1), (-35.2, 8.3), (67.0, 1.6), (48.9, 1.5),
                              (69.2, 2.3), (98.0, 1.9), (89.2, 2.3), (91.1, 2.8), (83.5, 2.3)),
    "nyc_brooklyn PROP": _row9((85.7, 1.5), (-35.2, 8.3), (83.1, 1.7), (42.2, 1.6),
                               (68.3, 1.8), (98.0, 1.9), (85.7, 2.5), (85.8, 2.2), (88.0, 2.4)),
    "nyc_brooklyn DISP": _row9((45.8, 0.7), (-35.2, 8.3), (44.1, 2.7), (57.4, 2.1),
                               (32.5, 2.9), (98.0, 1.9), (86.5, 1.6), (82.8, 2.2), (94.1, 1.7)),
    "shenzhen_downtown_west INF": _row9(
        (90.9, 0.7), (-7.7, 3.3), (90.1, 1.5), (90.4, 1.4), (42.2, 1.4), (95.5, 1.0),
        (87.0, 1.0), (90.4, 1.4), (88.8, 1.6)),
    "shenzhen_downtown_west DTV": _row9(
        (92.8, 1.3), (-7.7, 3.3), (89.7, 1.4), (84.9, 1.4), (60.5, 2.0), (95.5, 1.0),
        (92.5, 1.3), (90.7, 1.7), (90.8, 1.2)),
    "shenzhen_downtown_west PROP": _row9(
        (84.5, 1.0), (-7.7, 3.3), (85.5, 1.4), (86.5, 1.2), (59.8, 1.6), (95.5, 1.0),
        (83.3, 1.0), (83.6, 1.1), (87.4, 2.3)),
    "shenzhen_downtown_west DISP": _row9(
        (73.5, 2.6), (-7.7, 3.3), (83.2, 1.4), (92.5, 1.0), (89.3, 1.9), (98.0, 1.0),
        (89.0, 1.4), (92.5, 1.2), (91.8, 1.3)),
})

# --------------------------------------------------------------------------- Table 5
#: Supply chain, normalised to the MPC-Oracle. The transfer row has no SAC cells.
TABLE5 = _table({
    "1W3S-Heur": _row9((81.7, 1.8), (95.9, 2.4), (80.3, 1.5), (80.8, 1.7), (-203.6, 5.9),
                       (96.1, 2.0), (79.4, 1.6), (81.5, 1.5), (79.0, 1.9)),
    "1W3S-MPC": _row9((98.4, 1.8), (95.9, 2.3), (97.1, 2.4), (97.6, 1.6), (-145.9, 2.6),
                      (96.1, 2.0), (95.4, 2.0), (96.0, 1.6), (78.2, 1.9)),
    "1W10S-Heur": _row9((15.3, 3.0), (87.5, 1.7), (-199.1, 146.7), (4.54, 4.8),
                        (-1220.3, 4.8), (90.7, 1.1), (10.9, 2.8), (11.2, 4.1), (13.4, 2.8)),
    "1W10S-MPC": _row9((96.1, 1.4), (87.5, 1.7), (94.8, 1.0), (95.1, 1.4), (-1677.8, 257.1),
                       (90.7, 1.1), (91.8, 1.7), (91.8, 1.8), (6.0, 3.3)),
    "1W10S-MPC -> CAP": {
        "behaviour": (95.8, 1.3), "E2E BC": (39.9, 33.3), "E2E IQL": (45.8, 13.6),
        "E2E CQL": (-2110.0, 2.5), "OHIO BC": (86.7, 0.9), "OHIO IQL": (89.9, 1.4),
        "OHIO CQL": (32.2, 1.8)},
})

# --------------------------------------------------------------------------- runtime
#: Inference seconds per step on vehicle-routing graphs: ``(method, edges) -> PaperCell``
#: with method "E2E", "OHIO", "MPC-Oracle (T = 6)" or "MPC-Oracle (T = 12)".
RUNTIME: Mapping[tuple[str, int], PaperCell] = MappingProxyType({
    (method, edges): PaperCell(*v)
    for method, row in {
        "E2E": ((0.02, 0.04), (0.04, 0.00), (0.16, 0.01), (0.32, 0.01)),
        "OHIO": ((0.09, 0.01), (0.73, 0.01), (5.61, 0.04), (14.90, 0.25)),
        "MPC-Oracle (T = 6)": ((0.47, 0.02), (3.93, 0.38), (21.97, 2.58), (44.13, 2.76)),
        "MPC-Oracle (T = 12)": ((1.69, 0.28), (45.21, 3.5), (85.23, 7.92),
                                (163.06, 11.29)),
    }.items()
    # The paper's column order: 16,000, 10,000, 40,000, 90,000 edges.
    for edges, v in zip((16_000, 10_000, 40_000, 90_000), row, strict=True)
})
