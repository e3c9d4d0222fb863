"""render: draw each agent's policy as a graph (nodes = options, edges = terminal observations).

``render_policy(policy, model, path)`` writes ``.dot`` (Graphviz source, made with the
``graphviz`` package; no Graphviz binary needed) or ``.svg`` / ``.png``: laid out by Graphviz's ``dot``
when it is on PATH, else drawn with matplotlib in layers (breadth-first depth from the start).
An edge joins a node to the node that follows it and is labelled with the observations at
which the node's option terminated, summarised over the observation variables that matter.
"""

from __future__ import annotations

import shutil
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import MacdecError
from .model import Agent, CompiledModel
from .policy import AgentPolicy, Policy

MAX_LABEL_LINES = 4
MAX_RENDER_NODES = 500
"""Reachable nodes of one agent's policy that a picture may show (issue 20's budgets: 10,000
took minutes to draw, and a picture of more than a few hundred nodes cannot be read)."""


def printable(text: str) -> str:
    """``text`` with every unprintable character (newlines, NUL, bidi controls) escaped, so a
    name from the domain is one line of text in a picture, and valid XML in an SVG."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(text))


# ==================================================================================== graph data
@dataclass
class Edge:
    source: int  # node index, or -1 for the agent's start
    target: int
    label: list[str]


@dataclass
class AgentGraph:
    agent: str
    nodes: list[tuple[int, str]]  # (node index, option name), reachable nodes in node order
    edges: list[Edge] = field(default_factory=list)


def describe_set(
    agent: Agent, obs: list[int], universe: list[int] | None = None, limit: int = MAX_LABEL_LINES
) -> list[str]:
    """A few lines describing the observations ``obs`` among those of ``universe`` (default:
    all), over as few observation variables as tell them apart from the rest of the universe."""
    dims = [len(v.values) for v in agent.observations]
    every = list(range(agent.n_obs)) if universe is None else sorted(universe)
    chosen = set(obs)
    if not dims or chosen >= set(every):
        return ["any"]
    coords = {o: _coords(o, dims) for o in every}

    def exact(keep: list[int]) -> bool:
        inside = {tuple(coords[o][k] for k in keep) for o in every if o in chosen}
        return all((tuple(coords[o][k] for k in keep) in inside) == (o in chosen) for o in every)

    keep = list(range(len(dims)))
    for k in range(len(dims)):
        trial = [j for j in keep if j != k]
        if trial and exact(trial):
            keep = trial
    keys = sorted({tuple(coords[o][k] for k in keep) for o in chosen})
    best: list[str] | None = None
    for m in range(len(keep)):  # merge the values of one variable per line: the fewest lines win
        groups: dict[tuple[int, ...], list[int]] = {}
        for key in keys:
            groups.setdefault(key[:m] + key[m + 1 :], []).append(key[m])
        lines = []
        for rest, values in groups.items():
            parts = []
            for j, k in enumerate(keep):
                var = agent.observations[k]
                if j == m:
                    others = [v for v in range(len(var.values)) if v not in values]
                    if not others:
                        continue  # every value: this variable does not matter on this line
                    if len(others) < len(values):
                        parts.append(f"{var.name}≠" + "|".join(var.values[v] for v in others))
                    else:
                        parts.append(f"{var.name}=" + "|".join(var.values[v] for v in values))
                else:
                    parts.append(f"{var.name}={var.values[rest[j if j < m else j - 1]]}")
            lines.append(", ".join(parts) or "any")
        if best is None or len(lines) < len(best):
            best = lines
    assert best is not None
    if len(best) > limit:
        best = [*best[: limit - 1], f"… +{len(best) - limit + 1} more"]
    return best


def _coords(index: int, dims: list[int]) -> list[int]:
    out = []
    for size in reversed(dims):
        out.append(index % size)
        index //= size
    return out[::-1]


def _reachable(ap: AgentPolicy) -> list[int]:
    seen: set[int] = set()
    queue = deque(sorted(set(ap.start.values())))
    while queue:
        k = queue.popleft()
        if k not in seen:
            seen.add(k)
            queue.extend(c for _, c in sorted(ap.nodes[k].next.items()))
    return sorted(seen)


def policy_graphs(policy: Policy, model: CompiledModel) -> list[AgentGraph]:
    reachable = [_reachable(ap) for ap in policy.agents]
    for ap, nodes in zip(policy.agents, reachable, strict=True):
        if len(nodes) > MAX_RENDER_NODES:
            raise MacdecError(
                f"cannot draw the policy: agent {printable(ap.agent)[:40]} has {len(nodes):,} reachable "
                f"nodes; at most {MAX_RENDER_NODES:,} are drawn (simulate and codegen take larger policies)"
            )
    graphs = []
    for ap, agent, nodes in zip(policy.agents, model.agents, reachable, strict=True):
        g = AgentGraph(ap.agent, [(k, ap.nodes[k].option) for k in nodes])
        for source, branches in [(-1, ap.start)] + [(k, ap.nodes[k].next) for k in nodes]:
            by_target: dict[int, list[int]] = {}
            for o, target in sorted(branches.items()):
                by_target.setdefault(target, []).append(o)
            universe = sorted(branches)  # the observations this node can end under
            # the largest group reads best as "otherwise": the others are described exactly
            biggest = max(by_target, key=lambda t: len(by_target[t])) if len(by_target) > 1 else None
            for target, obs in by_target.items():
                label = ["otherwise"] if target == biggest else describe_set(agent, obs, universe)
                g.edges.append(Edge(source, target, label))
        graphs.append(g)
    return graphs


# ==================================================================================== graphviz
def _graphviz() -> Any:
    """The ``graphviz`` package (imported when needed; it ships no type information)."""
    import graphviz  # type: ignore[import-untyped]

    return graphviz


def policy_digraph(policy: Policy, model: CompiledModel) -> Any:
    """The policy as a ``graphviz.Digraph`` (one cluster per agent)."""
    graphviz = _graphviz()

    def label(lines: list[str]) -> Any:
        # each line literal (backslashes kept, no HTML), joined by Graphviz's newline escape
        return graphviz.nohtml("\\n".join(str(graphviz.escape(printable(line))) for line in lines))

    title = f"{policy.domain}: {policy.planner.get('name', 'policy')}"
    dot = graphviz.Digraph(
        "policy",
        graph_attr={"label": label([title]), "labelloc": "t", "rankdir": "TB", "fontname": "Helvetica"},
        node_attr={
            "shape": "box",
            "style": "rounded,filled",
            "fillcolor": "#eef3fb",
            "fontname": "Helvetica",
        },
        edge_attr={"fontname": "Helvetica", "fontsize": "10"},
    )
    for i, g in enumerate(policy_graphs(policy, model)):
        with dot.subgraph(name=f"cluster_{i}") as sub:
            sub.attr(label=label([f"agent {g.agent}"]))
            sub.node(
                f"a{i}_start", label=label(["start"]), shape="circle", style="filled", fillcolor="#dddddd"
            )
            for k, option in g.nodes:
                sub.node(f"a{i}_n{k}", label=label([option]))
            for e in g.edges:
                source = f"a{i}_start" if e.source < 0 else f"a{i}_n{e.source}"
                sub.edge(source, f"a{i}_n{e.target}", label=label(e.label))
    return dot


def policy_dot(policy: Policy, model: CompiledModel) -> str:
    return str(policy_digraph(policy, model).source)


# ==================================================================================== matplotlib
def _layers(g: AgentGraph) -> dict[int, int]:
    """Breadth-first depth of every node from the start."""
    children: dict[int, list[int]] = {}
    for e in g.edges:
        children.setdefault(e.source, []).append(e.target)
    depth: dict[int, int] = {}
    queue = deque((c, 0) for c in children.get(-1, []))
    while queue:
        k, d = queue.popleft()
        if k in depth:
            continue
        depth[k] = d
        queue.extend((c, d + 1) for c in children.get(k, []))
    return depth


INLINE_EDGE_LABELS = 6  # more edges than this in an agent's graph: numbered, listed below it


def _draw(policy: Policy, model: CompiledModel, path: Path, fmt: str) -> None:
    """Layered drawing with matplotlib (used when Graphviz's ``dot`` is not installed)."""
    import matplotlib
    from matplotlib.figure import Figure

    graphs = policy_graphs(policy, model)
    layouts = []
    for g in graphs:
        depth = _layers(g)
        rows: dict[int, list[int]] = {}
        for k, _ in g.nodes:
            rows.setdefault(depth[k], []).append(k)
        pos = {}
        for d, ks in rows.items():
            for j, k in enumerate(ks):
                pos[k] = (j - (len(ks) - 1) / 2, -(d + 1))
        layouts.append((pos, max((len(ks) for ks in rows.values()), default=1), len(rows)))
    legend_lines = max(
        (sum(len(e.label) for e in g.edges) if len(g.edges) > INLINE_EDGE_LABELS else 0) for g in graphs
    )
    width = sum(max(6.0 if legend_lines else 3.5, 2.4 * w) for _, w, _ in layouts)
    graph_h = max(2.5, 1.4 * (max((n for _, _, n in layouts), default=1) + 1))
    legend_h = 0.11 * legend_lines + (0.2 if legend_lines else 0.0)
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "macdec"}):
        fig = Figure(figsize=(width, graph_h + legend_h))
        fig.suptitle(printable(f"{policy.domain}: {policy.planner.get('name', 'policy')}"), parse_math=False)
        grid = fig.add_gridspec(
            2 if legend_h else 1, len(graphs), height_ratios=[graph_h, legend_h] if legend_h else None
        )
        for col, (g, (pos, w, n)) in enumerate(zip(graphs, layouts, strict=True)):
            ax = fig.add_subplot(grid[0, col])
            ax.set_title(printable(f"agent {g.agent}"), parse_math=False)
            ax.set_xlim(-w / 2 - 0.3, w / 2 + 0.3)
            ax.set_ylim(-n - 0.7, 0.5)
            ax.axis("off")
            names = {k: printable(option) for k, option in g.nodes}
            numbered = len(g.edges) > INLINE_EDGE_LABELS
            ax.text(
                0,
                0,
                "start",
                ha="center",
                va="center",
                fontsize=9,
                parse_math=False,
                bbox={"boxstyle": "circle", "fc": "#dddddd", "ec": "#555555"},
            )
            for k, (x, y) in pos.items():
                ax.text(
                    x,
                    y,
                    names[k],
                    ha="center",
                    va="center",
                    fontsize=9,
                    parse_math=False,
                    zorder=3,
                    bbox={"boxstyle": "round", "fc": "#eef3fb", "ec": "#335588"},
                )
            legend = []
            for number, e in enumerate(g.edges, start=1):
                src = (0.0, 0.0) if e.source < 0 else pos[e.source]
                dst = pos[e.target]
                text = str(number) if numbered else "\n".join(printable(line) for line in e.label)
                if numbered:
                    where = "start" if e.source < 0 else names[e.source]
                    legend.append(
                        f"{number}: {where} → {names[e.target]}: " + "; ".join(printable(x) for x in e.label)
                    )
                if e.source == e.target:
                    ax.annotate(
                        "",
                        xy=(dst[0] + 0.12, dst[1] + 0.12),
                        xytext=(dst[0] - 0.12, dst[1] + 0.12),
                        arrowprops={
                            "arrowstyle": "->",
                            "connectionstyle": "arc3,rad=-1.6",
                            "color": "#555555",
                        },
                    )
                    ax.text(
                        dst[0], dst[1] + 0.38, text, ha="center", va="bottom", fontsize=6, parse_math=False
                    )
                    continue
                back = dst[1] >= src[1]
                bend = 0.35 if back else 0.12 * ((number % 3) - 1)
                ax.annotate(
                    "",
                    xy=dst,
                    xytext=src,
                    zorder=1,
                    arrowprops={
                        "arrowstyle": "->",
                        "color": "#555555",
                        "shrinkA": 12,
                        "shrinkB": 12,
                        "connectionstyle": f"arc3,rad={bend}",
                    },
                )
                t = 0.5 if not numbered else 0.35 + 0.1 * (number % 3)
                mx, my = src[0] + t * (dst[0] - src[0]), src[1] + t * (dst[1] - src[1])
                ax.text(
                    mx + (0.25 if back else 0.0),
                    my,
                    text,
                    ha="center",
                    va="center",
                    fontsize=6,
                    zorder=2,
                    parse_math=False,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "#999999"},
                )
            if legend:
                lax = fig.add_subplot(grid[1, col])
                lax.axis("off")
                lax.text(
                    0.0,
                    1.0,
                    "\n".join(legend),
                    ha="left",
                    va="top",
                    fontsize=6,
                    parse_math=False,
                    transform=lax.transAxes,
                    family="monospace",
                )
        fig.savefig(path, format=fmt, metadata={"Date": None} if fmt == "svg" else None)


# ==================================================================================== entry point
def render_policy(policy: Policy, model: CompiledModel, path: str | Path) -> Path:
    """Write the policy picture to ``path`` (``.dot`` or ``.svg``); return the path."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".dot", ".gv", ".svg", ".png"):
        raise MacdecError(
            f"cannot render a policy as {path.suffix or 'a file without suffix'} (use .svg, .png or .dot)"
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix in (".dot", ".gv"):
        path.write_text(policy_dot(policy, model), encoding="utf-8")
    elif shutil.which("dot"):
        path.write_bytes(_graphviz().Source(policy_dot(policy, model)).pipe(format=suffix[1:]))
    else:
        _draw(policy, model, path, suffix[1:])
    return path
