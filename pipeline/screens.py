"""What ``plan`` and ``run`` print: the plan's table and counts, the run's screen (one line of counts, then the
domain's result) and its ``--json`` object."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pipeline.graph import PlanItem
from pipeline.stage import RunSummary

if TYPE_CHECKING:
    from pipeline.runner import RunReport


def print_plan(plan: list[PlanItem]) -> None:
    """``plan``'s table (stage, unit, action, reason), then its counts."""
    from rich.console import Console
    from rich.table import Table

    table = Table("stage", "unit", "action", "reason", box=None, pad_edge=False)
    for item in plan:
        style = {"run": "yellow", "pull": "cyan"}.get(item.action, "dim")
        table.add_row(item.unit.stage, str(item.unit), item.action,
                      "; ".join(r.detail for r in item.reasons), style=style)
    console = Console()
    console.print(table)
    console.print(plan_counts(plan))


def plan_counts(plan: list[PlanItem]) -> str:
    """``3 to run, 2 to pull, 40 to reuse, 50 not needed`` (pull and not needed only when there are some)."""
    count = {action: sum(i.action == action for i in plan) for action in ("run", "pull", "reuse", "skip")}
    parts = [f"{count['run']} to run"] + ([f"{count['pull']} to pull"] if count["pull"] else []) \
        + [f"{count['reuse']} to reuse"] + ([f"{count['skip']} not needed"] if count["skip"] else [])
    return ", ".join(parts)


# a unit's statuses, in the order the run's screen counts them
STATUSES = ("computed", "pulled", "reused", "unneeded", "failed", "skipped", "not run")


def run_counts(report: RunReport) -> dict[str, int]:
    """How many units ended in each status, the statuses with none left out, in STATUSES' order."""
    return {s: n for s in STATUSES if (n := sum(r.status == s for r in report.results))}


def print_run(report: RunReport, seconds: float, summary: RunSummary | None, units: bool) -> None:
    """The run's screen: per unit and per stage only with ``units``; then one line of counts, and the domain's
    result and the files it wrote."""
    if units:
        for result in report.results:
            if result.status == "computed":
                print(f"computed {result.unit}  ({result.seconds:.2f} s)")
        for stage, counts in report.counts_by_stage().items():
            print(f"{stage}: " + ", ".join(f"{counts[s]} {s}" for s in STATUSES if counts[s]))
    counts = run_counts(report)
    minutes, rest = divmod(round(seconds), 60)
    took = f"{minutes} min {rest} s" if minutes else f"{seconds:.1f} s"
    print(f"{len(report.results)} units: " + ", ".join(f"{n} {s}" for s, n in counts.items()) + f" in {took}"
          + ("" if units else " (--units lists them)"))
    not_run = counts.get("not run", 0)
    if not_run:
        print(f"{not_run} units not run: stopped after the first failure (--keep-going runs every unit that does not "
              f"need a failed one)")
    if summary is not None and summary.text:
        print(summary.text.rstrip("\n"))
        for path in summary.files:
            print(f"  {path}")


def run_json(report: RunReport, seconds: float, summary: RunSummary | None) -> dict[str, Any]:
    """What ``run --json`` prints: the counts, the time, per-stage counts, failures, recoveries and the result."""
    return {"counts": run_counts(report), "seconds": round(seconds, 3),
            "by_stage": {stage: dict(c) for stage, c in report.counts_by_stage().items()},
            "failed": [{"unit": str(r.unit), "kind": r.kind, "error": r.error} for r in report.failures],
            "recovered": [{"unit": str(r.unit), "error": r.error} for r in report.recovered],
            "result": None if summary is None else dict(summary.data),
            "files": [] if summary is None else [str(p) for p in summary.files]}
