"""Lines shared by the stages' one-screen summaries."""

from __future__ import annotations

from pathlib import Path

SHOWN = 10
"""Skipped inputs listed in a summary; the rest are in the stage's report."""


def skipped_lines(skipped: list[dict], noun: str) -> list[str]:
    """``skipped N <noun>(s):`` and the first few ``path[:line]: reason`` entries."""
    if not skipped:
        return []
    lines = [f"  skipped {len(skipped)} {noun}(s):"]
    lines += [f"    {s['path']}{':' + str(s['line']) if s.get('line') else ''}: {s['reason']}"
              for s in skipped[:SHOWN]]
    if len(skipped) > SHOWN:
        lines.append(f"    ... and {len(skipped) - SHOWN} more (see the report)")
    return lines


def tail_lines(previews: list[str], skipped: list[dict], noun: str, report: Path) -> list[str]:
    """Previews written, skipped inputs and the report path."""
    lines = []
    if previews:
        lines.append(f"  previews: {len(previews)} in {Path(previews[0]).parents[1]}")
    return lines + skipped_lines(skipped, noun) + [f"  report {report}"]
