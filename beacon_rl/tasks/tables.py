"""Cells of results.md (`beacon reproduce`): our figure beside the paper's, a rate with its interval and trials."""

from __future__ import annotations

from beacon_rl.tasks.task import get_row


def figure_cell(ours: float, paper, fmt: str = "{:.1f}") -> str:
    return f"{fmt.format(ours)} ({'-' if paper is None else paper})"


def interval_cell(m: dict, rate: str = "success_rate", ci: str = "success_ci95") -> str:
    """A rate in %, its 95% interval and its trial count."""
    lo, hi = m[ci]
    return f"{100 * m[rate]:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] n={m['episodes']}"


def rate_cell(m: dict, rate: str, ci: str, paper) -> str:
    return f"{interval_cell(m, rate, ci)} ({'-' if paper is None else paper})"


def seeds_cell(m: dict) -> str:
    """The between-seed spread: each seed's success rate (%), and the row's demonstrator on the same episodes."""
    spread = " / ".join(f"{100 * e['success_rate']:.0f}" for e in m["seeds"])
    demo = m.get("demonstrator_success_rate")
    return f"{spread} | {'-' if demo is None else f'{100 * demo:.0f}'}"


def rows_table(results: dict) -> list[str]:
    """The table of a task without its own (Task.results_table): each row's success rate and spread."""
    lines = ["| Row | SR % | SR by seed | Demo SR |", "|---|---|---|---|"]
    for name, m in results["rows"].items():
        row = get_row(name)
        sr = rate_cell(m, "success_rate", "success_ci95", row.paper.get("SR"))
        lines.append(f"| {row.label} (`{name}`) | {sr} | {seeds_cell(m)} |")
    return lines
