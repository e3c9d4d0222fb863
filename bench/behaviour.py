"""behaviour: what simulated robots did, measured from episode traces (the warehouse domains).

The input is a list of episode traces as recorded by
:func:`macdec_dsl.run_controllers.simulate_controllers` (or :func:`macdec_dsl.simulate.simulate`)
with ``trace=N``: per episode a list of per-step rows ``{"t", "agents": [{"agent", "option",
"action", "observation", "started"?, ...}], "reward"}``. A row's ``observation`` is what the
agent observed at step ``t`` (before acting), as the text of
:func:`macdec_dsl.observations.describe_obs` (``"(where=depot1, see_small=true, ...)"``) or as
the observation's index; ``started`` says whether the agent's option began at ``t`` (controller
traces). Traces without ``started`` (policy traces) count an option as started at ``t = 0`` and
wherever it differs from the agent's option at ``t - 1``.

Public API:

* :func:`decisions` -- every option start as a :class:`Decision` record (who, when, which
  option, the structured observation, the previous option, a summary of the agent's last
  depot visit, what the team was doing);
* :func:`crosstab` -- a generic contingency table (:class:`Crosstab`: counts and conditional
  frequencies) of records by two keys;
* the warehouse measures, each returning a :class:`Rate` (hits / total, plus a breakdown) or
  a :class:`Crosstab`: :func:`first_moves_split`, :func:`alone_at_large_waits`,
  :func:`large_deliveries_together`, :func:`signal_table`, :func:`signal_response`,
  :func:`light_table`, :func:`light_saw_large`, :func:`light_response`.

A measure with no events returns zero counts (``Rate.fraction`` is then ``None``), never an
exception. The names the measures look for (the depots, the observation variables ``where``,
``see_small``, ``see_large``, ``load``, ``others_here``, ``heard``, ``light1``/``light2``, and
the options ``go_to(d)``, ``off_and_go(d)``, ``pick_up_large``, ``signal1``/``signal2``,
``light_on(c)``) are those of ``domains/warehouse*.mdp``; they are module constants.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from macdec_dsl.errors import MacdecError
from macdec_dsl.model import Agent, CompiledModel
from macdec_dsl.runtime import obs_labels

__all__ = [
    "Crosstab",
    "Decision",
    "Rate",
    "alone_at_large_waits",
    "crosstab",
    "decisions",
    "destination",
    "first_moves_split",
    "large_deliveries_together",
    "light_response",
    "light_saw_large",
    "light_table",
    "observation_values",
    "seen_text",
    "signal_response",
    "signal_table",
]

DEPOTS = ("depot1", "depot2")
"""The depots (values of the observation ``where``)."""
MOVES = ("go_to", "off_and_go")
"""Options whose parameter is their destination (``go_to(depot1)``, ``off_and_go(depot2)``)."""
WAIT_LARGE = "pick_up_large"
SIGNALS = ("signal1", "signal2")
HEARD = {"sig1": "signal1", "sig2": "signal2"}
"""Value of the observation ``heard`` -> the signal option that produces it."""
LIGHTS = {"light1": "depot1", "light2": "depot2"}
"""Observation variable of each depot's light (seen from the waiting room)."""
LIGHT_OPTION = "light_on"
WAITING = "waiting"
DROPOFF = "dropoff"
NOTHING = "-"


# ---- records ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Visit:
    """An agent's most recent visit to a depot, up to and including some step: the depot, and
    whether the agent saw a small / large box at any step of the visit (``see_small`` /
    ``see_large``) and at its last step (``last_small`` / ``last_large``)."""

    depot: str
    saw_small: bool
    saw_large: bool
    last_small: bool
    last_large: bool
    first_t: int
    last_t: int


@dataclass(frozen=True)
class Decision:
    """One option start: agent ``agent`` (index ``index``) started ``option`` at step ``t`` of
    episode ``episode``, having observed ``obs`` (variable -> value name) at that step.

    ``previous`` is the agent's option at ``t - 1`` (None at ``t = 0``), ``history`` the
    agent's observations from ``t = 0`` to ``t``; ``visit`` its most recent depot visit up to
    and including ``t`` (None if it has not been in a depot). ``team`` is every agent's option
    at ``t`` (this one's included; agent name -> option), ``team_where`` every agent's location
    at ``t`` and ``team_started`` which agents started an option at ``t``."""

    episode: int
    agent: str
    index: int
    t: int
    option: str
    obs: dict[str, str]
    previous: str | None
    visit: Visit | None
    team: dict[str, str]
    team_where: dict[str, str]
    team_started: frozenset[str]
    history: tuple[dict[str, str], ...] = field(repr=False, compare=False)

    @property
    def first(self) -> bool:
        """Whether this is the agent's first option of the episode."""
        return self.t == 0

    @property
    def seen(self) -> str:
        """What the agent saw on its last depot visit (see :func:`seen_text`)."""
        return seen_text(self.visit)


def seen_text(visit: Visit | None) -> str:
    """``"depot1: large"``, ``"depot2: small+large"``, ``"depot1: nothing"``..., or ``"no depot
    yet"``: the depot of the visit and the boxes seen at any step of it."""
    if visit is None:
        return "no depot yet"
    boxes = [name for name, saw in (("small", visit.saw_small), ("large", visit.saw_large)) if saw]
    return f"{visit.depot}: {'+'.join(boxes) if boxes else 'nothing'}"


def destination(option: str | None) -> str | None:
    """The depot a moving option heads for (``go_to(depot1)`` -> ``depot1``), else None."""
    if option is None:
        return None
    match = re.fullmatch(r"(\w+)\((\w+)\)", option)
    if match and match.group(1) in MOVES and match.group(2) in DEPOTS:
        return match.group(2)
    return None


def observation_values(agent: Agent, observation: str | int) -> dict[str, str]:
    """An agent's observation (index, or the text of ``describe_obs``) as variable -> value."""
    names = [v.name for v in agent.observations]
    if isinstance(observation, int):
        return dict(zip(names, obs_labels(agent, observation), strict=True))
    text = observation.strip()
    if not (text.startswith("(") and text.endswith(")")):
        raise MacdecError(f"not an observation of agent {agent.name}: {observation!r}")
    body = text[1:-1].strip()
    out: dict[str, str] = {}
    for part in body.split(", ") if body else []:
        name, sep, value = part.partition("=")
        if not sep:
            raise MacdecError(f"not an observation of agent {agent.name}: {observation!r}")
        out[name] = value
    if list(out) != names:
        raise MacdecError(f"the observation {observation!r} does not belong to agent {agent.name}")
    return out


def decisions(model: CompiledModel, traces: Sequence[Sequence[dict[str, Any]]]) -> list[Decision]:
    """Every option start in ``traces`` (see the module docstring), in episode, step and agent
    order."""
    agents = model.agents
    names = [a.name for a in agents]
    out: list[Decision] = []
    for episode, trace in enumerate(traces):
        histories: list[list[dict[str, str]]] = [[] for _ in agents]
        visits: list[Visit | None] = [None for _ in agents]
        prev_options: list[str | None] = [None for _ in agents]
        for row in trace:
            entries = row["agents"]
            if [e["agent"] for e in entries] != names:
                raise MacdecError("the trace does not belong to this model (its agents differ)")
            t = int(row["t"])
            obs = [observation_values(agents[i], e["observation"]) for i, e in enumerate(entries)]
            started = []
            for i, e in enumerate(entries):
                if "started" in e:
                    started.append(bool(e["started"]) or t == 0)
                else:
                    started.append(t == 0 or e["option"] != prev_options[i])
            for i in range(len(agents)):
                histories[i].append(obs[i])
                visits[i] = _visit(visits[i], obs[i], t)
            team = {names[i]: str(e["option"]) for i, e in enumerate(entries)}
            where = {names[i]: obs[i].get("where", "") for i in range(len(agents))}
            team_started = frozenset(names[i] for i in range(len(agents)) if started[i])
            for i, e in enumerate(entries):
                if started[i]:
                    out.append(
                        Decision(
                            episode=episode,
                            agent=names[i],
                            index=i,
                            t=t,
                            option=str(e["option"]),
                            obs=obs[i],
                            previous=prev_options[i],
                            visit=visits[i],
                            team=team,
                            team_where=where,
                            team_started=team_started,
                            history=tuple(histories[i]),
                        )
                    )
                prev_options[i] = str(e["option"])
    return out


def _visit(visit: Visit | None, obs: dict[str, str], t: int) -> Visit | None:
    where = obs.get("where")
    if where not in DEPOTS:
        return visit
    small, large = obs.get("see_small") == "true", obs.get("see_large") == "true"
    if visit is not None and visit.depot == where and visit.last_t == t - 1:
        return Visit(
            where, visit.saw_small or small, visit.saw_large or large, small, large, visit.first_t, t
        )
    return Visit(where, small, large, small, large, t, t)


# ---- tables ----------------------------------------------------------------------------------


Key = str | Callable[[Any], Any]


@dataclass
class Crosstab:
    """Counts of records by (row value, column value); rows and columns in first-seen order
    unless given. ``row_freq(r, c)`` = P(column c | row r); ``col_freq(r, c)`` = P(row r |
    column c) (0.0 for an empty row or column)."""

    rows: list[str]
    cols: list[str]
    counts: dict[str, dict[str, int]]
    row_name: str = "row"
    col_name: str = "col"

    @property
    def total(self) -> int:
        return sum(sum(r.values()) for r in self.counts.values())

    def count(self, row: str, col: str) -> int:
        return self.counts.get(row, {}).get(col, 0)

    def row_total(self, row: str) -> int:
        return sum(self.counts.get(row, {}).values())

    def col_total(self, col: str) -> int:
        return sum(r.get(col, 0) for r in self.counts.values())

    def row_freq(self, row: str, col: str) -> float:
        n = self.row_total(row)
        return self.count(row, col) / n if n else 0.0

    def col_freq(self, row: str, col: str) -> float:
        n = self.col_total(col)
        return self.count(row, col) / n if n else 0.0

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for JSON): rows, cols, counts, and P(col | row) per row."""
        return {
            "row_name": self.row_name,
            "col_name": self.col_name,
            "rows": list(self.rows),
            "cols": list(self.cols),
            "counts": {r: {c: self.count(r, c) for c in self.cols} for r in self.rows},
            "row_freq": {r: {c: round(self.row_freq(r, c), 6) for c in self.cols} for r in self.rows},
        }

    def format(self, freq: bool = True) -> str:
        """Plain aligned text: per cell the count and (``freq``) P(col | row)."""
        head = [f"{self.row_name} \\ {self.col_name}", *self.cols, "total"]
        body = []
        for r in self.rows:
            cells = [r]
            for c in self.cols:
                n = self.count(r, c)
                cells.append(f"{n} ({self.row_freq(r, c):.0%})" if freq else str(n))
            cells.append(str(self.row_total(r)))
            body.append(cells)
        if not body:
            return f"{head[0]}: no events"
        widths = [max(len(line[k]) for line in [head, *body]) for k in range(len(head))]
        lines = [
            "  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip()
            for line in [head, *body]
        ]
        return "\n".join(lines)


def _getter(key: Key) -> Callable[[Any], Any]:
    if callable(key):
        return key
    return lambda record: getattr(record, key) if not isinstance(record, dict) else record[key]


def crosstab(
    records: Iterable[Any],
    row: Key,
    col: Key,
    rows: Sequence[str] | None = None,
    cols: Sequence[str] | None = None,
    row_name: str | None = None,
    col_name: str | None = None,
) -> Crosstab:
    """Count ``records`` by ``row`` and ``col`` (attribute or key names, or functions of a
    record; values are turned into text). ``rows`` / ``cols`` fix the order and keep empty
    rows / columns; values outside them are still counted and appended."""
    get_row, get_col = _getter(row), _getter(col)
    row_order: list[str] = list(rows or [])
    col_order: list[str] = list(cols or [])
    counts: dict[str, dict[str, int]] = {}
    for record in records:
        r, c = str(get_row(record)), str(get_col(record))
        if r not in row_order:
            row_order.append(r)
        if c not in col_order:
            col_order.append(c)
        counts.setdefault(r, {})
        counts[r][c] = counts[r].get(c, 0) + 1
    return Crosstab(
        rows=row_order,
        cols=col_order,
        counts=counts,
        row_name=row_name or (row if isinstance(row, str) else "row"),
        col_name=col_name or (col if isinstance(col, str) else "col"),
    )


@dataclass
class Rate:
    """``hits`` out of ``total`` events; ``detail``: a breakdown (what was counted how)."""

    hits: int
    total: int
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def fraction(self) -> float | None:
        """hits / total, or None when there were no events."""
        return self.hits / self.total if self.total else None

    def to_dict(self) -> dict[str, Any]:
        detail = {k: v.to_dict() if isinstance(v, Crosstab) else v for k, v in self.detail.items()}
        return {"hits": self.hits, "total": self.total, "fraction": self.fraction, "detail": detail}

    def __str__(self) -> str:
        f = self.fraction
        return f"{self.hits}/{self.total}" + ("" if f is None else f" = {f:.1%}")


# ---- scenario 1 ------------------------------------------------------------------------------


def first_moves_split(records: Sequence[Decision], episodes: int | None = None) -> Rate:
    """The fraction of episodes whose robots' first moves go to different depots.

    A robot's first move is the first option it starts that heads for a depot (``go_to(d)`` or
    ``off_and_go(d)``, whatever options came before it, e.g. ``go_to(waiting)``). An episode
    is *split* when the first moves of its robots cover both depots: for two robots, they go
    to different depots; for three (or more), not all of them go to the same depot (at least
    one robot heads for each depot). Robots that never head for a depot are left out; an
    episode where fewer than two robots do is counted, and is not split. ``total`` is the
    number of episodes: ``episodes`` if given (episodes without any decision count too), else
    the number of episodes seen in ``records``. ``detail["patterns"]``: episodes per pattern
    of first depots in agent order (e.g. ``"depot1,depot2"``, ``"-"`` for a robot that never
    went)."""
    firsts: dict[int, dict[int, str]] = {}
    agents: dict[int, str] = {}
    seen_episodes: set[int] = set()
    for d in records:
        seen_episodes.add(d.episode)
        agents[d.index] = d.agent
        target = destination(d.option)
        if target is not None:
            firsts.setdefault(d.episode, {}).setdefault(d.index, target)
    total = episodes if episodes is not None else len(seen_episodes)
    order = sorted(agents)
    patterns: dict[str, int] = {}
    hits = 0
    for e in range(total) if episodes is not None else sorted(seen_episodes):
        first = firsts.get(e, {})
        pattern = ",".join(first.get(i, NOTHING) for i in order) or NOTHING
        patterns[pattern] = patterns.get(pattern, 0) + 1
        if set(first.values()) >= set(DEPOTS):
            hits += 1
    return Rate(hits, total, {"patterns": dict(sorted(patterns.items()))})


def alone_at_large_waits(records: Sequence[Decision]) -> Rate:
    """Among decisions of an empty-handed robot in a depot that sees a large box and no other
    robot (observation ``load == empty``, ``where`` a depot, ``see_large``, not
    ``others_here``), the fraction choosing ``pick_up_large`` (waiting for a partner).
    ``detail["options"]``: how often each option was chosen there."""
    chosen: dict[str, int] = {}
    for d in records:
        o = d.obs
        if (
            o.get("load") == "empty"
            and o.get("where") in DEPOTS
            and o.get("see_large") == "true"
            and o.get("others_here") == "false"
        ):
            chosen[d.option] = chosen.get(d.option, 0) + 1
    total = sum(chosen.values())
    return Rate(chosen.get(WAIT_LARGE, 0), total, {"options": dict(sorted(chosen.items()))})


def large_deliveries_together(model: CompiledModel, traces: Sequence[Sequence[dict[str, Any]]]) -> Rate:
    """Large-box drop-offs made by at least two robots together.

    An *attempt* is a step at which at least one robot holding a large box at the drop-off
    (its observation: ``load == large``, ``where == dropoff``) does ``drop``; ``hits`` are the
    attempts in which at least two robots do (a large box is delivered only so). ``detail``:
    ``deliveries`` (= hits), ``lone_attempts``, ``episodes_with_delivery``, ``episodes`` and
    ``by_robots`` (attempts per number of robots dropping)."""
    agents = model.agents
    hits = total = 0
    by_robots: dict[str, int] = {}
    with_delivery = 0
    for trace in traces:
        delivered = False
        for row in trace:
            k = 0
            for i, e in enumerate(row["agents"]):
                if e["action"] != "drop":
                    continue
                o = observation_values(agents[i], e["observation"])
                if o.get("load") == "large" and o.get("where") == DROPOFF:
                    k += 1
            if k:
                total += 1
                by_robots[str(k)] = by_robots.get(str(k), 0) + 1
                if k >= 2:
                    hits += 1
                    delivered = True
        with_delivery += delivered
    return Rate(
        hits,
        total,
        {
            "deliveries": hits,
            "lone_attempts": total - hits,
            "episodes_with_delivery": with_delivery,
            "episodes": len(traces),
            "by_robots": dict(sorted(by_robots.items())),
        },
    )


# ---- scenario 2 ------------------------------------------------------------------------------


def signal_table(records: Sequence[Decision], signals: Sequence[str] = SIGNALS) -> Crosstab:
    """Signal sent (rows: the options ``signals``) x what the sender saw on its last depot visit
    (columns: :func:`seen_text`, e.g. ``"depot1: large"``). ``row_freq`` gives P(saw | signal),
    ``col_freq`` P(signal | saw). Every signal has a row, sent or not."""
    sent = [d for d in records if d.option in signals]
    return crosstab(
        sent, "option", lambda d: d.seen, rows=list(signals), row_name="signal", col_name="sender saw"
    )


def _meaning(table: Crosstab) -> dict[str, str | None]:
    """Per signal, the depot its senders had most often last visited (None if never sent)."""
    out: dict[str, str | None] = {}
    for signal in table.rows:
        per_depot = {
            d: sum(table.count(signal, c) for c in table.cols if c.startswith(d + ":")) for d in DEPOTS
        }
        best = max(per_depot.values())
        out[signal] = None if best == 0 else max(DEPOTS, key=lambda d: per_depot[d])
    return out


def signal_response(
    model: CompiledModel,
    traces: Sequence[Sequence[dict[str, Any]]],
    records: Sequence[Decision] | None = None,
) -> dict[str, Any]:
    """What a robot does after hearing a signal.

    A *hearing* is a step at which an agent's observation ``heard`` is a signal (``sig1``,
    ``sig2``). Its *response* is the depot the agent's next depot-bound option heads for
    (:func:`destination`), the first one started at or after that step and before it hears a
    signal again; ``"none"`` if there is none. The signal's *meaning* is the depot its senders
    had most often last visited when they sent it (from :func:`signal_table`).

    Returns ``{"table": Crosstab heard x response, "options": Crosstab heard x the first option
    started at or after the hearing ("none" if none), "meaning": {signal: depot or None},
    "follows": Rate (responses equal to the meaning; hearings of a signal without a meaning
    are left out), "sender_depot": Rate (responses equal to the depot the sender had last
    visited)}``."""
    recs = decisions(model, traces) if records is None else list(records)
    meaning = _meaning(signal_table(recs))
    by_agent: dict[tuple[int, int], list[Decision]] = {}
    for d in recs:
        by_agent.setdefault((d.episode, d.index), []).append(d)
    agents = model.agents
    events: list[dict[str, Any]] = []
    for e, trace in enumerate(traces):
        visits: list[Visit | None] = [None for _ in agents]
        prev_row: dict[str, Any] | None = None
        for row in trace:
            t = int(row["t"])
            obs = [observation_values(agents[i], x["observation"]) for i, x in enumerate(row["agents"])]
            for i, o in enumerate(obs):
                heard = o.get("heard")
                if heard in HEARD:
                    senders = []
                    if prev_row is not None:
                        senders = [
                            j
                            for j, x in enumerate(prev_row["agents"])
                            if j != i
                            and x["option"] == HEARD[heard]  # the option (its action may be named otherwise)
                            and obs[j].get("where") == o.get("where")
                        ]
                    last = visits[senders[0]] if senders else None
                    sender_depot = last.depot if last is not None else None
                    events.append(
                        {
                            "episode": e,
                            "index": i,
                            "t": t,
                            "signal": HEARD[heard],
                            "sender_depot": sender_depot,
                        }
                    )
            prev_row = row
            for i, o in enumerate(obs):
                visits[i] = _visit(visits[i], o, t)
    hearing_times: dict[tuple[int, int], list[int]] = {}
    for ev in events:
        hearing_times.setdefault((ev["episode"], ev["index"]), []).append(ev["t"])
    for ev in events:
        key = (ev["episode"], ev["index"])
        later = [u for u in hearing_times[key] if u > ev["t"]]
        until = min(later) if later else None
        response, first = "none", "none"
        for d in by_agent.get(key, []):
            if d.t < ev["t"] or (until is not None and d.t >= until):
                continue
            if first == "none":
                first = d.option
            target = destination(d.option)
            if target is not None:
                response = target
                break
        ev["response"], ev["next_option"] = response, first
    table = crosstab(
        events,
        "signal",
        "response",
        rows=list(SIGNALS),
        cols=[*DEPOTS, "none"],
        row_name="heard",
        col_name="next depot",
    )
    options = crosstab(
        events, "signal", "next_option", rows=list(SIGNALS), row_name="heard", col_name="next option"
    )
    meant = [ev for ev in events if meaning.get(ev["signal"]) is not None]
    follows = Rate(sum(ev["response"] == meaning[ev["signal"]] for ev in meant), len(meant))
    known = [ev for ev in events if ev["sender_depot"] is not None]
    sender = Rate(sum(ev["response"] == ev["sender_depot"] for ev in known), len(known))
    return {
        "table": table,
        "options": options,
        "meaning": meaning,
        "follows": follows,
        "sender_depot": sender,
    }


# ---- scenario 3 ------------------------------------------------------------------------------


def _light_colour(option: str) -> str | None:
    match = re.fullmatch(rf"{LIGHT_OPTION}\((\w+)\)", option)
    return match.group(1) if match else None


def light_table(records: Sequence[Decision]) -> Crosstab:
    """Light colour set (rows: the colours of the ``light_on(c)`` options started) x what the
    robot saw in that depot during its visit so far (columns: :func:`seen_text`)."""
    lit = [d for d in records if _light_colour(d.option) is not None]
    return crosstab(
        lit, lambda d: _light_colour(d.option), lambda d: d.seen, row_name="light set", col_name="robot saw"
    )


def light_saw_large(table: Crosstab) -> dict[str, Rate]:
    """Per colour (the rows of :func:`light_table`): how many of its settings were made by a
    robot that had seen a large box in that depot during its visit (columns ``"depotN: large"``,
    ``"depotN: small+large"``), out of all its settings."""
    return {
        colour: Rate(
            sum(n for seen, n in table.counts.get(colour, {}).items() if seen.endswith("large")),
            table.row_total(colour),
        )
        for colour in table.rows
    }


def light_response(records: Sequence[Decision]) -> Rate:
    """Among decisions of a robot in the waiting room that sees at least one light on, the
    fraction whose option is ``off_and_go(d)`` for a depot ``d`` whose light it sees on.
    ``detail["table"]``: lights seen (``"depot1=blue, depot2=dark"``) x option chosen."""
    events = []
    for d in records:
        if d.obs.get("where") != WAITING:
            continue
        on = {depot: d.obs.get(var, "dark") for var, depot in LIGHTS.items()}
        if all(v == "dark" for v in on.values()):
            continue
        target = destination(d.option)
        hit = d.option.startswith("off_and_go(") and target is not None and on.get(target, "dark") != "dark"
        events.append((d, on, hit))
    table = crosstab(
        events,
        lambda ev: ", ".join(f"{k}={v}" for k, v in ev[1].items()),
        lambda ev: ev[0].option,
        row_name="lights seen",
        col_name="option",
    )
    return Rate(sum(hit for _, _, hit in events), len(events), {"table": table})
