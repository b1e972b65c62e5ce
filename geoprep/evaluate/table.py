"""The metrics table in the paper's layout (Tables 2-4): error metrics, then accuracies."""

from __future__ import annotations

from collections.abc import Sequence

from geoprep.evaluate.metrics import METRICS

HEADERS = ("AbsRel", "SqRel", "RMSE", "RMSElog", "log10", "1.25", "1.25^2", "1.25^3")
_ERRORS = 5


def format_table(rows: Sequence[tuple[str, str, dict[str, float]]], cap: float) -> str:
    """A plain-text table, one row per (method, category, metrics), under a cap line.

    ``| Method | Category | AbsRel SqRel RMSE RMSElog log10 | 1.25 1.25^2 1.25^3 |``, three
    decimals, as the paper prints them.
    """
    names = [m for m, _, _ in rows] + ["Method"]
    cats = [c for _, c, _ in rows] + ["Category"]
    wm, wc = max(map(len, names)), max(map(len, cats))
    cells = [f"{h:>8}" for h in HEADERS]
    head = f"{'Method':<{wm}} | {'Category':<{wc}} | {' '.join(cells[:_ERRORS])} | {' '.join(cells[_ERRORS:])}"
    group = (f"{'':<{wm}} | {'':<{wc}} | {'Error metric':^{9 * _ERRORS - 1}} | "
             f"{'Accuracy (delta <)':^{9 * (len(METRICS) - _ERRORS) - 1}}")
    rule = "-" * len(head)
    lines = [f"Depth: cap {cap:g}m", rule, group, head, rule]
    for method, category, metrics in rows:
        values = [f"{metrics[k]:>8.3f}" for k in METRICS]
        lines.append(f"{method:<{wm}} | {category:<{wc}} | {' '.join(values[:_ERRORS])} | "
                     f"{' '.join(values[_ERRORS:])}")
    lines.append(rule)
    return "\n".join(lines)
