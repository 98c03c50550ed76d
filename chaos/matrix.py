"""The resilience matrix: one row per sweep point of the chaos experiments, as JSON, Markdown and a plot.

`matrix_row` reduces one chaos run's report.json to a row (fault strength, verdict, safety,
worst deviation, recovery, messages affected); `write_matrix` writes ``resilience.json``,
``resilience.md`` and ``resilience.png`` (matplotlib optional: the plot is skipped without it).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["matrix_markdown", "matrix_row", "write_matrix"]

COLUMNS = ("experiment", "param", "value", "verdict", "min_separation_m", "deviation_max_m", "steady_deviation_m",
           "steady_tracking", "recovery_s", "sent", "dropped", "delayed", "duplicated", "corrupted")


def _check(chaos: dict[str, Any], name: str) -> Any:
    return next((c.get("value") for c in chaos.get("checks", []) if c.get("name") == name), None)


def axis_unit(kind: str | None, param: str, units: str) -> tuple[float, str]:
    """How a sweep parameter is shown: ``(scale, unit)`` -- a probability in %, a time in ms (an
    experiment in seconds) or steps, anything else as it is."""
    from chaos.faults import KINDS

    model = KINDS.get(kind or "")
    if model is not None and param in model.PROB_PARAMS:
        return 100.0, "%"
    if model is not None and param in model.TIME_PARAMS:
        return (1000.0, "ms") if units == "seconds" else (1.0, "steps")
    return 1.0, ""


def _swept_kind(point: Any, param: str, value: Any) -> str | None:
    """The kind of the fault a sweep point varied (the one whose ``param`` has that value)."""
    plan = getattr(point, "plan", None)
    for f in getattr(plan, "faults", ()):
        if param in f.model.PARAMS and getattr(f.model, param) == value:
            return f.model.kind
    return None


def matrix_row(experiment: str, point: Any, report: dict[str, Any], run_dir: Path | str | None = None) -> dict:
    """One row of the matrix from a chaos run's report (``point``: the experiment point that ran)."""
    chaos = report.get("chaos", {})
    param, value = point.point if getattr(point, "point", None) else ("", None)
    scale, unit = axis_unit(_swept_kind(point, param, value), param, getattr(point, "units", "seconds"))
    recov = [r.get("recovery_s") for r in chaos.get("recovery", [])]
    never = any(r is None for r in recov)
    totals = chaos.get("totals", {})
    uavs = report.get("uavs", [])
    return {
        "experiment": experiment,
        "point": getattr(point, "name", experiment),
        "param": param,
        "value": value,
        "shown": None if value is None else value * scale,  # the value in `unit` (a rate in %, a delay in ms)
        "unit": unit,
        "verdict": chaos.get("verdict", "error"),
        "ok": bool(chaos.get("ok", False)),
        "min_separation_m": report.get("fleet", {}).get("min_separation_m"),
        "deviation_max_m": max((u["deviation_max_m"] for u in uavs), default=None),
        "steady_deviation_m": _check(chaos, "max_deviation_m"),
        "steady_tracking": _check(chaos, "max_tracking_error"),
        "recovery_s": None if never or not recov else max(recov),
        "recovered": not never,
        **{k: totals.get(k, 0) for k in ("sent", "dropped", "delayed", "duplicated", "corrupted")},
        "error": chaos.get("error"),
        "run_dir": None if run_dir is None else str(run_dir),
    }


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def matrix_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The resilience table as Markdown (one table per experiment)."""
    out = ["# Resilience matrix", "",
           "One fleet run per sweep point. `steady` values are the worst outside faults and their recovery; "
           "recovery is the longest time from a heal until every UAV the fault affected has fresh references and "
           "its deviation and tracking error are known and back within the hypothesis bounds (`never`: not "
           "within the run). Messages count control-link puts seen by the "
           "chaos links.", ""]
    for exp in dict.fromkeys(r["experiment"] for r in rows):
        sub = [r for r in rows if r["experiment"] == exp]
        param = sub[0]["param"] or "point"
        if sub[0].get("unit"):
            param = f"{param} ({sub[0]['unit']})"
        head = [param, "verdict", "min sep m", "dev max m", "steady dev m", "steady track", "recovery s",
                "sent", "dropped", "delayed", "dup", "corrupt"]
        out += [f"## {exp}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in sub:
            rec = "never" if not r["recovered"] else _fmt(r["recovery_s"])
            cells = [_fmt(r.get("shown", r["value"]) if r["param"] else r["point"]), r["verdict"],
                     _fmt(r["min_separation_m"]),
                     _fmt(r["deviation_max_m"]), _fmt(r["steady_deviation_m"]), _fmt(r["steady_tracking"]), rec,
                     _fmt(r["sent"]), _fmt(r["dropped"]), _fmt(r["delayed"]), _fmt(r["duplicated"]),
                     _fmt(r["corrupted"])]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def _plot(rows: Sequence[dict[str, Any]], path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    exps = [e for e in dict.fromkeys(r["experiment"] for r in rows) if any(r["param"] for r in rows
                                                                          if r["experiment"] == e)]
    if not exps:
        return None
    fig, axes = plt.subplots(2, len(exps), figsize=(4.5 * len(exps), 6), squeeze=False)
    for j, exp in enumerate(exps):
        sub = [r for r in rows if r["experiment"] == exp]
        x = [r.get("shown", r["value"]) for r in sub]
        colours = ["tab:green" if r["ok"] else "tab:red" for r in sub]
        dev = [r["deviation_max_m"] if r["deviation_max_m"] is not None else float("nan") for r in sub]
        rec = [r["recovery_s"] if r["recovery_s"] is not None else float("nan") for r in sub]
        for ax, y, label in ((axes[0][j], dev, "max twin-edge deviation (m)"), (axes[1][j], rec, "recovery (s)")):
            ax.plot(x, y, color="0.6", lw=1)
            ax.scatter(x, y, c=colours, zorder=3)
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        ax = axes[1][j]  # a point that never recovered: a red x at the top of the panel, labelled
        never = [xi for xi, r in zip(x, sub, strict=True) if not r["recovered"]]
        finite = [y for y in rec if y == y]
        top = max(finite + [0.0]) * 1.15 + 0.1
        if never:
            ax.scatter(never, [top] * len(never), marker="x", color="tab:red", zorder=3, label="never recovered")
            ax.legend(fontsize=7, loc="upper left")
        ax.set_ylim(bottom=0, top=top * 1.1)
        axes[0][j].set_title(exp)
        unit = sub[0].get("unit")
        axes[1][j].set_xlabel(sub[0]["param"] + (f" ({unit})" if unit else ""))
    fig.suptitle("Resilience (green: hypothesis held, red: deviated)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_matrix(rows: Sequence[dict[str, Any]], out_dir: Path | str) -> list[Path]:
    """Write ``resilience.json``, ``resilience.md`` and (with matplotlib) ``resilience.png``."""
    from common.records import write_json_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "resilience.json", out / "resilience.md"]
    write_json_atomic(paths[0], {"schema": 1, "rows": list(rows)})
    paths[1].write_text(matrix_markdown(rows), encoding="utf-8")
    png = _plot(rows, out / "resilience.png")
    if png is not None:
        paths.append(png)
    return paths
