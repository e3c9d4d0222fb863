"""timeline: one simulated episode as a picture (one row per robot, a bar per option run).

``render_timeline(model, trace, path)`` takes one episode trace as recorded by
:func:`macdec_dsl.simulate.simulate` or :func:`macdec_dsl.run_controllers.simulate_controllers`
(``trace=1``; a list of ``{"t", "agents": [{"agent", "option", "action", ...}], "reward"}``
rows) and draws it with matplotlib as ``.svg`` or ``.png``. A bar is one run of an option: it
starts where the trace says ``"started"`` (controller traces), else where the option changes.
Steps with a positive reward (e.g. a box delivered) are marked on a reward row at the top and
by a dotted line across the robots' rows.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .errors import MacdecError
from .model import CompiledModel
from .render import printable


def option_runs(trace: list[dict[str, Any]], agent: int) -> list[tuple[int, int, str]]:
    """(first step, last step + 1, option) of each option run of one agent."""
    runs: list[tuple[int, int, str]] = []
    for row in trace:
        entry = row["agents"][agent]
        t, option = int(row["t"]), str(entry["option"])
        if not runs or entry.get("started") is True or runs[-1][2] != option:
            runs.append((t, t + 1, option))
        else:
            first, _, name = runs[-1]
            runs[-1] = (first, t + 1, name)
    return runs


def render_timeline(
    model: CompiledModel, trace: list[dict[str, Any]], path: str | Path, title: str | None = None
) -> Path:
    """Draw one episode (see the module docstring); return the path written."""
    import matplotlib
    from matplotlib.figure import Figure

    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in ("svg", "png"):
        raise MacdecError(
            f"cannot draw a timeline as {path.suffix or 'a file without suffix'} (use .svg or .png)"
        )
    if not trace:
        raise MacdecError("the trace is empty: simulate with a trace to draw a timeline")
    agents = [a.name for a in model.agents]
    if [e["agent"] for e in trace[0]["agents"]] != agents:
        raise MacdecError("the trace does not belong to this model (its agents differ)")
    horizon = int(trace[-1]["t"]) + 1
    options = sorted({str(e["option"]) for row in trace for e in row["agents"]})
    path.parent.mkdir(parents=True, exist_ok=True)
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "macdec"}):
        cmap = matplotlib.colormaps["tab20"]
        colour = {name: cmap(k % 20) for k, name in enumerate(options)}
        fig = Figure(figsize=(max(6.0, 0.35 * horizon + 2.0), 1.0 + 0.7 * (len(agents) + 1)))
        ax = fig.add_subplot()
        n = len(agents)
        for i in range(n):
            y = n - 1 - i
            for first, end, option in option_runs(trace, i):
                ax.barh(
                    y,
                    end - first,
                    left=first,
                    height=0.6,
                    color=colour[option],
                    edgecolor="#333333",
                    linewidth=0.6,
                )
                ax.text(
                    first + (end - first) / 2,
                    y,
                    printable(option),
                    ha="center",
                    va="center",
                    fontsize=7,
                    clip_on=True,
                    parse_math=False,
                )
        total = 0.0
        for row in trace:
            r, t = float(row["reward"]), int(row["t"])
            total += r
            if r > 0:
                ax.plot([t + 0.5], [n], marker="*", markersize=11, color="#d4a000", linestyle="none")
                ax.text(t + 0.5, n + 0.3, f"{r:+g}", ha="center", va="bottom", fontsize=7, parse_math=False)
                ax.axvline(t + 0.5, color="#d4a000", linestyle=":", linewidth=0.8, zorder=0)
        ax.set_yticks(list(range(n + 1)), labels=[*(printable(a) for a in reversed(agents)), "reward > 0"])
        for tick in ax.get_yticklabels():
            tick.set_parse_math(False)
        ax.set_xlim(0, horizon)
        ax.set_ylim(-0.6, n + 0.9)
        ax.set_xlabel("time step")
        heading = (
            title if title is not None else f"{model.name}: one episode, return {total:g} (undiscounted)"
        )
        ax.set_title(printable(heading), parse_math=False)
        ax.grid(axis="x", alpha=0.3)
        fig.tight_layout()
        metadata = {"Date": None} if fmt == "svg" else None
        fig.savefig(path, format=fmt, metadata=metadata)
    return path
