"""codegen: one stand-alone Python controller per robot, from a policy and its compiled model.

``generate(policy, model, out_dir)`` writes ``out_dir/<agent>.py`` for every agent plus a
``README.md`` saying how to wire them. The generated modules depend on the Python standard
library only (the ``smach`` flavour imports ``smach`` when its machine is built, not on import).

How it is made safe and reproducible:

* :func:`build_spec` computes a plain spec (dicts, lists, ints and :class:`Fragment` strings)
  from the policy and the model; the jinja2 templates in ``codegen/`` only lay it out.
* Every table (the first state, the next state of each state, each option's initiation set,
  action and stop probability) is printed as an ordered ``if ...: return ...`` rule list over
  the observation variables it depends on (:mod:`macdec_dsl.rules`: exact on every observation,
  deterministic), laid out as ``ruff format`` would; ``tables=True`` (``--tables``) prints the
  tables in full instead. :func:`stale_files` tells whether written files are still current.
* Every piece of text a template can print is a :class:`Fragment`: either an identifier
  checked by :func:`ident` / :class:`Namespace` (valid, not a keyword, not clashing), or a
  literal made by :func:`lit` (``repr``), :func:`docstring` or :func:`comment`. The jinja
  environment's ``finalize`` hook refuses anything else, so a name from the domain can never
  be spliced into the code as code, whatever it contains.
* Every output is compiled with ``compile()`` and its imports checked against an allow-list
  before anything is written; the files are written to a temporary folder beside the target
  and then moved into place, so an error leaves nothing half-written.
* No timestamps, stable orders: identical inputs give byte-identical files.
"""

from __future__ import annotations

import ast
import builtins
import itertools
import keyword
import math
import os
import re
import shutil
import sys
import tempfile
import textwrap
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .errors import MacdecError
from .model import Agent, CompiledModel, ObsVariable
from .policy import AgentPolicy, Policy, validate_policy
from .resources import templates_dir
from .rules import Condition, Rules, decision_rules

Target = Literal["python", "smach"]
TARGETS: tuple[str, ...] = ("python", "smach")
DEFAULT_COMMAND = "macdec codegen POLICY --model MODEL -o controllers"
MAX_CODEGEN_NODES = 5_000
"""Reachable nodes of one agent's policy that codegen turns into states (issue 20's budgets:
codegen takes about a millisecond per state; the planners' policies have hundreds)."""

# Standard-library modules a generated controller may import (smach only in the smach flavour).
ALLOWED_IMPORTS = {"__future__", "dataclasses", "enum", "random", "collections.abc", "typing"}
SMACH_IMPORTS = {"smach"}

# Names the generated module defines or imports itself; domain-derived names never take them.
MODULE_NAMES = {
    "annotations",
    "dataclasses",
    "enum",
    "random",
    "Callable",
    "Any",
    "Protocol",
    "TypeVar",
    "DOMAIN",
    "AGENT",
    "HORIZON",
    "MODEL_HASH",
    "OPTIONS",
    "OPTION_OF",
    "START",
    "TRANSITIONS",
    "first_state",
    "FIRST_STATES",
    "SUCCESSORS",
    "END",
    "HORIZON_REACHED",
    "Observation",
    "Option",
    "Controller",
    "Robot",
    "State",
    "run",
    "execute_option",
    "build_state_machine",
    "obs",
}
FIELD_RESERVED = {"cls", "self", "rest", "index", "from_values", "from_index", "label", "obs"}
MEMBER_RESERVED = {"name", "value", "mro"}
STATE_RESERVED = MEMBER_RESERVED | {"START", "end", "horizon", "task_over"}
SUFFIXES = {"applicable": "_applicable", "action": "_action", "stop": "_stop_probability"}
RETURN_TYPES = {"applicable": "bool", "action": "str", "stop": "float"}
LINE_LENGTH = 110  # as the repository's ruff configuration: the output is ruff-format clean
# The smach machine's own outcomes: a state label never equals one of them.
END, HORIZON_OUTCOME, START_LABEL = "end", "horizon", "START"


# ==================================================================================== fragments
class Fragment(str):
    """Text that is safe to print in the generated file where the template puts it."""

    __slots__ = ()


def py_str(value: str) -> str:
    """A Python string literal for ``value``, double-quoted where possible, every unprintable
    character escaped (``repr`` does that), checked by parsing it back."""
    text = repr(value)
    if text.startswith("'") and '"' not in value and "'" not in value:
        text = '"' + text[1:-1] + '"'
    if ast.literal_eval(text) != value:  # pragma: no cover - a bug in the quoting above
        raise AssertionError("string literal quoting failed")
    return text


def lit(value: object) -> Fragment:
    """A Python literal for a str, int, float, bool or None (never anything else)."""
    if isinstance(value, str):
        return Fragment(py_str(value))
    if value is None or isinstance(value, bool | int):
        return Fragment(repr(value))
    if isinstance(value, float):
        if not math.isfinite(value):
            raise MacdecError(f"cannot emit the number {value!r} in a controller")
        return Fragment(repr(value))
    raise TypeError(f"no literal for {type(value).__name__}")


def _escape_char(c: str) -> str:
    code = ord(c)
    if code < 0x100:
        return f"\\x{code:02x}"
    if code < 0x10000:
        return f"\\u{code:04x}"
    return f"\\U{code:08x}"


def docstring(text: str, indent: str = "") -> Fragment:
    """A triple-quoted string literal whose value is ``text`` (checked by parsing it back).

    Lines after the first are indented by ``indent``; a multi-line docstring ends with its
    closing quotes on a line of their own."""
    if "\n" in text:
        lines = text.split("\n")
        text = "\n".join(lines[:1] + [(indent + line) if line else "" for line in lines[1:]]) + "\n" + indent
    out = []
    for j, c in enumerate(text):
        if c == "\\":
            out.append("\\\\")
        elif c == '"' and (j + 1 == len(text) or text[j + 1] == '"'):
            out.append('\\"')  # no run of three quotes, and none against the closing ones
        elif c == "\n":
            out.append("\n")
        elif not c.isprintable():
            out.append(_escape_char(c))
        else:
            out.append(c)
    literal = '"""' + "".join(out) + '"""'
    if ast.literal_eval(literal) != text:  # pragma: no cover - a bug in the escaping above
        raise AssertionError("docstring escaping failed")
    return Fragment(literal)


def text_repr(value: str) -> str:
    """``value`` quoted for prose (docstrings, comments): one printable line (``repr``)."""
    return repr(value)


def plain(value: str) -> str:
    """``value`` as is if it is a plain name, else :func:`text_repr`."""
    if re.fullmatch(r"[A-Za-z0-9_()\[\], .=+-]+", value) and value.strip() == value and value:
        return value
    return repr(value)


def comment(text: str) -> Fragment:
    """A ``# ...`` comment; ``text`` must be one printable line (use :func:`text_repr` for names)."""
    if not text.isprintable():
        raise AssertionError(f"comment text is not one printable line: {text!r}")
    return Fragment("# " + text if text else "#")


def md_code(text: str) -> Fragment:
    """Markdown inline code showing ``text`` (one line; backticks fenced)."""
    one_line = "".join(c if c.isprintable() else _escape_char(c) for c in text)
    longest = max((len(m) for m in re.findall(r"`+", one_line)), default=0)
    fence = "`" * (longest + 1)
    pad = " " if one_line.startswith("`") or one_line.endswith("`") or not one_line.strip() else ""
    return Fragment(f"{fence}{pad}{one_line}{pad}{fence}")


def md_line(text: str) -> Fragment:
    """One printable line of text (for a fenced Markdown block)."""
    return Fragment("".join(c if c.isprintable() else _escape_char(c) for c in text))


def md_fence(text: str) -> Fragment:
    """A code fence longer than any run of backticks in ``text``."""
    return Fragment("`" * max(3, 1 + max((len(m) for m in re.findall(r"`+", text)), default=0)))


def _finalize(value: object) -> object:
    """jinja2 ``finalize``: only fragments and numbers may be printed into a template."""
    import jinja2

    if isinstance(value, Fragment | jinja2.Undefined):  # StrictUndefined raises when printed
        return value
    if isinstance(value, bool):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    raise TypeError(
        f"codegen template printed a raw {type(value).__name__} {value!r}: wrap it with lit() or ident()"
    )


# ==================================================================================== names
_RESERVED_WORDS = set(keyword.kwlist) | set(keyword.softkwlist) | set(dir(builtins))


def ident(text: str, fallback: str = "x") -> str:
    """A valid ASCII Python identifier derived from ``text`` (not yet de-duplicated)."""
    t = text.strip()
    if re.fullmatch(r"-\d+", t):
        t = "minus_" + t[1:]
    t = re.sub(r"[^0-9A-Za-z_]", "_", t)
    t = re.sub(r"_+", "_", t).strip("_")
    if not t:
        t = fallback
    if t[0].isdigit():
        t = fallback[0] + t
    return t


def camel(text: str, fallback: str = "X") -> str:
    parts = [p for p in ident(text, fallback.lower()).split("_") if p]
    out = "".join(p[:1].upper() + p[1:] for p in parts)
    if out[0].isdigit():
        out = fallback + out
    return out


class Namespace:
    """Hands out identifiers that are valid, not reserved and pairwise distinct.

    ``alloc(base, suffixes)`` returns a stem such that every ``stem + suffix`` is free (and
    takes them all): options get three functions each, and none may clash with anything."""

    def __init__(self, reserved: Iterable[str] = (), casefold: bool = False) -> None:
        self.casefold = casefold
        self.taken: set[str] = set()
        for name in reserved:
            self.taken.add(self._key(name))

    def _key(self, name: str) -> str:
        return name.casefold() if self.casefold else name

    def _free(self, name: str) -> bool:
        return (
            name.isidentifier()
            and not keyword.iskeyword(name)
            and name not in _RESERVED_WORDS
            and not name.startswith("_")
            and self._key(name) not in self.taken
        )

    def alloc(self, base: str, suffixes: Sequence[str] = ("",)) -> str:
        stem = base
        k = 1
        while not all(self._free(stem + s) for s in suffixes):
            k += 1
            stem = f"{base}_{k}"
        for s in suffixes:
            self.taken.add(self._key(stem + s))
        return stem


def module_names(model: CompiledModel) -> list[str]:
    """The file stem (module name) of each agent's controller, in agent order."""
    reserved = {"readme", "smach", "controllers", "test", "tests", *sys.stdlib_module_names}
    ns = Namespace(reserved, casefold=True)
    out = []
    for agent in model.agents:
        base = ident(agent.name, "agent")
        out.append(ns.alloc(base if ns._free(base) else base + "_controller"))
    return out


# ==================================================================================== tables
def _dims(agent: Agent) -> list[int]:
    return [len(v.values) for v in agent.observations]


def _decode(agent: Agent, index: int) -> list[int]:
    out = []
    for size in reversed(_dims(agent)):
        out.append(index % size)
        index //= size
    return out[::-1]


def _relevant(table: np.ndarray, dims: list[int]) -> list[int]:
    """Observation variables the table depends on (it is constant along every other one)."""
    if not dims:
        return []
    arr = table.reshape(dims)
    return [
        k
        for k in range(len(dims))
        if not np.array_equal(arr, np.broadcast_to(arr.take([0], axis=k), arr.shape))
    ]


def profile(values: Sequence[Any], agent: Agent) -> tuple[list[int], list[tuple[tuple[int, ...], Any]]]:
    """(relevant variables, rows) of a table over the observation tuples: each row is the
    value indices of the relevant variables (mixed radix order) and the table's value there."""
    dims = _dims(agent)
    arr = np.array(values, dtype=object)
    rel = _relevant(arr, dims) if len(values) > 1 else []
    if not dims:
        return [], [((), values[0])]
    grid = arr.reshape(dims)
    rows = []
    for combo in np.ndindex(*[dims[k] for k in rel]):
        key = [0] * len(dims)
        for k, v in zip(rel, combo, strict=True):
            key[k] = int(v)
        rows.append((tuple(int(c) for c in combo), grid[tuple(key)]))
    return rel, rows


# ==================================================================================== spec
def _describe(agent: Agent, index: int) -> str:
    values = _decode(agent, index)
    if not agent.observations:
        return "()"
    return ", ".join(f"{v.name}={v.values[k]}" for v, k in zip(agent.observations, values, strict=True))


# What a policy's planner record holds besides its settings: timings, statistics, the values it
# compared. The header's "planner:" line leaves them out (they differ between identical plans).
PLANNER_RECORDS = {
    "seconds",
    "stats",
    "planner_value",
    "try_seeds",
    "try_values",
    "try_chosen",
    "evaluation",
    "mechanisms",
    "fallback_reason",
    "odp_levels_done",
}


def _setting_text(value: Any) -> str | None:
    """A planner setting as text (None for lists: records, not settings)."""
    if isinstance(value, bool | int):
        return str(value)
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, str):
        return value if value.isprintable() else text_repr(value)
    if isinstance(value, dict):
        inner = [f"{k}={t}" for k, v in value.items() if (t := _setting_text(v)) is not None]
        return "(" + ", ".join(inner) + ")"
    return None


def planner_text(planner: dict[str, Any]) -> str:
    """The planner and its settings on one line, without timings or statistics."""
    if not planner:
        return "unknown"
    name = str(planner.get("name", "unknown"))
    rest = []
    for key, value in planner.items():
        if key == "name" or key in PLANNER_RECORDS or value is None:
            continue
        if key in ("algorithm", "fallback") and value == name:
            continue
        if key in ("time_limited", "interrupted") and value is False:
            continue
        text = _setting_text(value)
        if text is not None:
            rest.append(f"{key}={text}")
    return f"{name} ({', '.join(rest)})" if rest else name


def _value_text(value: dict[str, Any] | None) -> str:
    if not value or not isinstance(value.get("value"), int | float):
        return "not evaluated"
    extra = [str(value[k]) for k in ("kind",) if k in value]
    if "horizon" in value:
        extra.append(f"horizon {value['horizon']}")
    if "ci95" in value:
        extra.append(f"95% CI ±{float(value['ci95']):.6f}")
    return f"{float(value['value']):.6f}" + (f" ({', '.join(extra)})" if extra else "")


def reachable_nodes(ap: AgentPolicy) -> list[int]:
    """Nodes reachable from the start, in node order."""
    seen: set[int] = set()
    queue = deque(sorted(set(ap.start.values())))
    while queue:
        k = queue.popleft()
        if k in seen:
            continue
        seen.add(k)
        queue.extend(c for _, c in sorted(ap.nodes[k].next.items()))
    return sorted(seen)


# ==================================================================================== rules as code
def _codes(values: Sequence[Any]) -> tuple[np.ndarray, list[Any]]:
    """Each value's code (0, 1, ... in order of first appearance) and the distinct values."""
    distinct: dict[Any, int] = {}
    codes = [distinct.setdefault(v, len(distinct)) for v in values]
    return np.array(codes, dtype=np.int64), list(distinct)


def table_rules(
    values: Sequence[Any], agent: Agent, care: Sequence[bool] | None = None
) -> tuple[Rules, list[Any]]:
    """The decision rules of a table over the agent's observations (see :mod:`macdec_dsl.rules`)
    and the distinct values their codes stand for."""
    codes, distinct = _codes(values)
    return decision_rules(codes, _dims(agent), care), distinct


class _Test:
    """One condition as code: ``subject op member`` or ``subject op (members)``."""

    def __init__(self, subject: str, op: str, members: list[str]) -> None:
        self.subject, self.op, self.members = subject, op, members

    def text(self) -> str:
        if self.op in ("is", "is not"):
            return f"{self.subject} {self.op} {self.members[0]}"
        return f"{self.subject} {self.op} ({', '.join(self.members)})"


def _test(cond: Condition, var: dict[str, Any]) -> _Test:
    """``cond`` as a test of the observation's field, in the shortest of ``is``, ``is not``,
    ``in`` and ``not in``."""
    members = [f"{var['cls']}.{m['ident']}" for m in var["members"]]
    inside = list(cond.values)
    outside = [k for k in range(len(members)) if k not in cond.values]
    subject = f"obs.{var['field']}"
    if len(inside) == 1:
        return _Test(subject, "is", [members[inside[0]]])
    if len(outside) == 1:
        return _Test(subject, "is not", [members[outside[0]]])
    if len(inside) <= len(outside):
        return _Test(subject, "in", [members[k] for k in inside])
    return _Test(subject, "not in", [members[k] for k in outside])


def _operand(pad: str, lead: str, test: _Test) -> list[str]:
    """One operand of a broken boolean chain, as ``ruff format`` lays it out."""
    line = f"{pad}{lead}{test.text()}"
    if len(line) <= LINE_LENGTH or test.op in ("is", "is not"):
        return [line]
    tail = f"{pad}{test.op} ({', '.join(test.members)})"
    if len(tail) <= LINE_LENGTH:
        return [f"{pad}{lead}{test.subject}", tail]
    return (
        [f"{pad}{lead}{test.subject}", f"{pad}{test.op} ("]
        + [f"{pad}    {m}," for m in test.members]
        + [f"{pad})"]
    )


def _chain(pad: str, head: str, tests: list[_Test], op: str, tail: str) -> list[str]:
    """``head test op test ... tail`` laid out as ``ruff format`` does at this indent."""
    one = f"{pad}{head}{f' {op} '.join(t.text() for t in tests)}{tail}"
    if len(one) <= LINE_LENGTH:
        return [one]
    if len(tests) == 1 and tests[0].op not in ("is", "is not"):
        t = tests[0]
        return (
            [f"{pad}{head}{t.subject} {t.op} ("] + [f"{pad}    {m}," for m in t.members] + [f"{pad}){tail}"]
        )
    lines = [f"{pad}{head}("]
    for k, t in enumerate(tests):
        lines.extend(_operand(pad + "    ", "" if k == 0 else f"{op} ", t))
    return [*lines, f"{pad}){tail}"]


def _comment_lines(text: str, pad: str) -> list[Fragment]:
    """``text`` as ``# ...`` comment lines at this indent, wrapped at spaces."""
    lines = textwrap.wrap(text, LINE_LENGTH - len(pad) - 2, break_long_words=False, break_on_hyphens=False)
    return [Fragment(pad + comment(line)) for line in lines or [""]]


def _tuple_lines(pad: str, head: str, items: list[str], tail: str) -> list[Fragment]:
    """``head (item, ...) tail`` laid out as ``ruff format`` does (one item a line if too long)."""
    one = f"{pad}{head}({', '.join(items)}{',' if len(items) == 1 else ''}){tail}"
    if len(one) <= LINE_LENGTH or not items:
        return [Fragment(one)]
    return [Fragment(x) for x in [f"{pad}{head}(", *(f"{pad}    {i}," for i in items), f"{pad}){tail}"]]


def _complement(cond: Condition, size: int) -> Condition:
    return Condition(cond.var, tuple(k for k in range(size) if k not in cond.values))


def rules_code(
    rules: Rules, statement: Sequence[str], variables: list[dict[str, Any]], pad: str = "    "
) -> list[Fragment]:
    """The body of a function that follows ``rules``: one ``if`` per rule, each ending in the
    statement of its value (``statement[code]``), then the default's statement."""
    lines: list[str] = []
    for value, run in itertools.groupby(rules.rules, key=lambda r: r.value):
        # rules in a row with the same value may go in any order: the one-condition ones
        # become one ``if a or b:``, in variable order
        group = list(run)
        singles = sorted((r for r in group if len(r.conditions) == 1), key=lambda r: r.conditions[0].var)
        chains = [[r.conditions[0] for r in singles]] if singles else []
        chains += [list(r.conditions) for r in group if len(r.conditions) != 1]
        for conditions in chains:
            if not conditions:  # matches whatever is left: nothing after it is reached
                return [Fragment(x) for x in [*lines, pad + statement[value]]]
            tests = [_test(c, variables[c.var]) for c in conditions]
            op = "or" if conditions is chains[0] and singles else "and"
            lines.extend(_chain(pad, "if ", tests, op, ":"))
            lines.append(pad + "    " + statement[value])
    lines.append(pad + statement[rules.default])
    return [Fragment(x) for x in lines]


def bool_code(rules: Rules, truth: Sequence[bool], variables: list[dict[str, Any]]) -> list[Fragment]:
    """Like :func:`rules_code` for a yes/no table; one rule becomes one ``return`` of a
    condition (its complement, by De Morgan, when the rule says no)."""
    if len(rules.rules) == 1 and rules.rules[0].conditions:
        rule = rules.rules[0]
        if truth[rule.value]:
            tests, op = [_test(c, variables[c.var]) for c in rule.conditions], "and"
        else:
            tests = [
                _test(_complement(c, variables[c.var]["size"]), variables[c.var]) for c in rule.conditions
            ]
            op = "or"
        return [Fragment(x) for x in _chain("    ", "return ", tests, op, "")]
    return rules_code(rules, [f"return {lit(bool(t))}" for t in truth], variables)


def _say(cond: Condition, var: ObsVariable) -> str:
    """``cond`` in the domain's words: ``where=waiting``, ``load!=empty``, ``where in {a, b}``."""
    inside = [var.values[k] for k in cond.values]
    outside = [v for v in var.values if v not in inside]
    name = plain(var.name)
    if len(inside) == 1:
        return f"{name}={plain(inside[0])}"
    if len(outside) == 1:
        return f"{name}!={plain(outside[0])}"
    if len(inside) <= len(outside):
        return f"{name} in {{{', '.join(plain(v) for v in inside)}}}"
    return f"{name} not in {{{', '.join(plain(v) for v in outside)}}}"


def rules_text(rules: Rules, names: Sequence[str], agent: Agent) -> str:
    """The rules in one line of prose: ``a=x -> first; else -> second``."""
    said = [
        " and ".join(_say(c, agent.observations[c.var]) for c in rule.conditions) + f" -> {names[rule.value]}"
        for rule in rules.rules
    ]
    if not said:
        return f"-> {names[rules.default]}"
    return "; ".join([*said, f"else -> {names[rules.default]}"])


def _successors_text(rules: Rules, names: Sequence[str], agent: Agent) -> str:
    """The states the rules can pick and what they read (when the rules are too long to say)."""
    order: list[str] = []
    for code in [r.value for r in rules.rules] + [rules.default]:
        if names[code] not in order:
            order.append(names[code])
    by = ", ".join(plain(agent.observations[k].name) for k in rules.support)
    return f"-> {', '.join(order)}" + (f" (by {by})" if by else "")


# ==================================================================================== option functions
def _function_spec(
    kind: str, values: Sequence[Any], agent: Agent, var_specs: list[dict[str, Any]], skip: Any = None
) -> dict[str, Any]:
    """A table of the model as the ``--tables`` flavour prints it: a dict over the values of
    the variables it depends on (see :func:`profile`)."""
    rel, rows = profile(values, agent)
    emitted = [(key, v) for key, v in rows if skip is None or v != skip]
    if not rel:
        constant = rows[0][1]
        return {
            "constant": True,
            "value": _value_literal(kind, constant, agent),
            "defined": constant != skip,
            "rows": [],
            "depends": [],
            "key": Fragment(""),
            "key_type": Fragment(""),
        }
    names = [var_specs[k] for k in rel]
    if len(rel) == 1:
        key_expr = Fragment(f"obs.{names[0]['field']}")
        key_type = Fragment(str(names[0]["cls"]))
    else:
        key_expr = Fragment("(" + ", ".join(f"obs.{n['field']}" for n in names) + ")")
        key_type = Fragment("tuple[" + ", ".join(str(n["cls"]) for n in names) + "]")
    out_rows = []
    for key, v in emitted:
        members = [f"{names[j]['cls']}.{names[j]['members'][c]['ident']}" for j, c in enumerate(key)]
        key_lit = members[0] if len(members) == 1 else "(" + ", ".join(members) + ")"
        out_rows.append({"key": Fragment(key_lit), "value": _value_literal(kind, v, agent)})
    return {
        "constant": False,
        "value": Fragment(""),
        "defined": True,
        "rows": out_rows,
        "depends": [agent.observations[k].name for k in rel],
        "key": key_expr,
        "key_type": key_type,
    }


def _value_literal(kind: str, value: Any, agent: Agent) -> Fragment:
    if kind == "applicable":
        return lit(bool(value))
    if kind == "action":
        return lit(agent.actions[int(value)]) if int(value) >= 0 else lit(None)
    return lit(float(value))


def _table_function(
    kind: str,
    values: Sequence[Any],
    agent: Agent,
    variables: list[dict[str, Any]],
    name: str,
    option: Fragment,
) -> tuple[list[Fragment], list[Fragment], list[str]]:
    """(table lines, body lines, variables read) of an option function, ``--tables`` flavour."""
    fn = _function_spec(kind, values, agent, variables, skip=-1 if kind == "action" else None)
    table = "_" + name + "_table"
    if fn["constant"]:
        body = f"return {fn['value']}" if fn["defined"] else f"return _lookup({{}}, None, {option}, obs)"
        return [], [Fragment("    " + body)], []
    lines = [f"{table}: dict[{fn['key_type']}, {RETURN_TYPES[kind]}] = {{"]
    lines += [f"    {row['key']}: {row['value']}," for row in fn["rows"]]
    lines.append("}")
    if kind == "action":
        body = f"return _lookup({table}, {fn['key']}, {option}, obs)"
    else:
        body = f"return {table}[{fn['key']}]"
    return [Fragment(x) for x in lines], [Fragment("    " + body)], fn["depends"]


def _rule_function(
    kind: str, values: Sequence[Any], agent: Agent, variables: list[dict[str, Any]], option: Fragment
) -> list[Fragment]:
    """The body lines of an option function as decision rules."""
    rules, distinct = table_rules(values, agent)
    if kind == "applicable":
        return bool_code(rules, [bool(v) for v in distinct], variables)
    if kind == "action":
        statements = [
            f"return {lit(agent.actions[int(v)])}" if int(v) >= 0 else f"raise _no_action({option}, obs)"
            for v in distinct
        ]
    else:
        statements = [f"return {lit(float(v))}" for v in distinct]
    return rules_code(rules, statements, variables)


# ==================================================================================== build_spec
def build_spec(
    policy: Policy,
    model: CompiledModel,
    agent_index: int,
    target: str,
    command: str,
    module: str,
    tables: bool = False,
) -> dict[str, Any]:
    """The plain data a template lays out for one agent (see the module docstring); ``tables``
    prints every table in full instead of as decision rules."""
    agent = model.agents[agent_index]
    ap = policy.agents[agent_index]
    module_ns = Namespace(MODULE_NAMES)

    # observation variables: one enum class and one dataclass field each (fields must not
    # shadow the classes: from_values and from_index use both)
    classes = [module_ns.alloc(camel(var.name, "V")) for var in agent.observations]
    field_ns = Namespace(FIELD_RESERVED | set(classes))
    variables: list[dict[str, Any]] = []
    stride = agent.n_obs
    for var, cls in zip(agent.observations, classes, strict=True):
        stride //= len(var.values)
        member_ns = Namespace(MEMBER_RESERVED)
        members = [
            {"ident": Fragment(member_ns.alloc(ident(label, "v"))), "label": lit(label)}
            for label in var.values
        ]
        variables.append(
            {
                "name": lit(var.name),
                "label_prefix": lit(var.name + "="),
                "doc": docstring(f"Values of the observation variable {text_repr(var.name)}.", "    "),
                "field": Fragment(field_ns.alloc(ident(var.name, "var"))),
                "cls": Fragment(cls),
                "size": len(var.values),
                "stride": stride,
                "members": members,
                "bool": var.values == ["false", "true"],
                "int": all(re.fullmatch(r"-?\d+", v) for v in var.values),
            }
        )

    def obs_entry(index: int, value: str, indent: int) -> Fragment:
        """``Observation(...): value,`` laid out as ``ruff format`` would at this indent."""
        values = _decode(agent, index)
        args = [
            f"{v['field']}={v['cls']}.{v['members'][k]['ident']}"
            for v, k in zip(variables, values, strict=True)
        ]
        pad = " " * indent
        one = f"{pad}Observation({', '.join(args)}): {value},"
        if len(one) <= LINE_LENGTH or not args:
            return Fragment(one)
        inner = f"{pad}    {', '.join(args)}"
        if len(inner) <= LINE_LENGTH:
            return Fragment(f"{pad}Observation(\n{inner}\n{pad}): {value},")
        lines = "\n".join(f"{pad}    {a}," for a in args)
        return Fragment(f"{pad}Observation(\n{lines}\n{pad}): {value},")

    labels = {o: _describe(agent, o) or "()" for o in range(agent.n_obs)}
    if len(set(labels.values())) != len(labels):
        raise MacdecError(
            f"agent {agent.name}: two observations have the same description; rename their values"
        )

    # options: three plain functions each, from the model's tables
    options: list[dict[str, Any]] = []
    stop_function: dict[str, str] = {}
    for opt in agent.options:
        stem = module_ns.alloc(ident(opt.name, "option"), tuple(SUFFIXES.values()))
        stop_function[opt.name] = stem + SUFFIXES["stop"]
        what = {
            "applicable": f"Whether option {text_repr(opt.name)} may start under ``obs`` (its initiation set).",
            "action": f"The primitive action option {text_repr(opt.name)} takes under ``obs``.",
            "stop": f"Probability that option {text_repr(opt.name)} terminates on receiving ``obs`` after a step.",
        }
        functions = []
        for kind, values in (("applicable", opt.init), ("action", opt.action), ("stop", opt.stop)):
            name = stem + SUFFIXES[kind]
            if tables:
                table, body, depends = _table_function(kind, values, agent, variables, name, lit(opt.name))
                text = what[kind]
                if depends:
                    text += "\n\nDepends on " + ", ".join(text_repr(d) for d in depends) + "."
                elif body and "_lookup" not in body[0]:
                    text += "\n\nThe same under every observation."
            else:
                table, body = [], _rule_function(kind, values, agent, variables, lit(opt.name))
                text = what[kind]
            functions.append(
                {
                    "name": Fragment(name),
                    "rtype": Fragment(RETURN_TYPES[kind]),
                    "doc": docstring(text, "    "),
                    "table": table,
                    "body": body,
                }
            )
        options.append(
            {
                "name": lit(opt.name),
                "ident": Fragment(stem),
                "primitive": opt.primitive,
                "comment": comment(
                    f"option {text_repr(opt.name)}"
                    + (" (a primitive action)" if opt.primitive else "")
                    + f": terminates under {len(opt.terminal)} of {agent.n_obs} observations"
                ),
                "functions": functions,
            }
        )

    # policy nodes -> states
    nodes = reachable_nodes(ap)
    per_option: dict[str, int] = {}
    for k in nodes:
        per_option[ap.nodes[k].option] = per_option.get(ap.nodes[k].option, 0) + 1
    state_ns = Namespace(STATE_RESERVED)
    seen_count: dict[str, int] = {}
    state_of: dict[int, str] = {}
    for k in nodes:
        name = ap.nodes[k].option
        base = ident(name, "state")
        if per_option[name] > 1:
            seen_count[name] = seen_count.get(name, 0) + 1
            base = f"{base}_{seen_count[name]}"
        state_of[k] = state_ns.alloc(base)
    state_rank = {state_of[k]: rank for rank, k in enumerate(nodes)}  # node order, for successors()
    terminal_of = {o.name: o.terminal for o in agent.options}

    def entries(table: dict[int, int], indent: int) -> list[dict[str, Any]]:
        """One entry per observation of a START / TRANSITIONS table (the --tables flavour)."""
        return [
            {
                "entry": obs_entry(o, f"State.{state_of[c]}", indent),
                "label": lit(labels[o]),
                "target_label": lit(state_of[c]),
            }
            for o, c in sorted(table.items())
        ]

    def successors(rules: Rules, names: list[str]) -> list[dict[str, Any]]:
        """One outcome per state the rules can pick (the rules flavour), in state order."""
        picked = {names[r.value] for r in rules.rules} | {names[rules.default]}
        order = sorted((s for s in picked if s in state_rank), key=state_rank.__getitem__)
        return [{"label": lit(s), "target_label": lit(s), "target": Fragment(s)} for s in order]

    # the first state: a rule list over the initial observation (-1: no first option there)
    first = [ap.start.get(o, -1) for o in range(agent.n_obs)]
    start_rules, start_values = table_rules(first, agent)
    start_names = [state_of[v] if v >= 0 else "(none)" for v in start_values]
    start_code = rules_code(
        start_rules,
        [f"return State.{state_of[v]}" if v >= 0 else "raise _no_first_option(obs)" for v in start_values],
        variables,
    )
    states = []
    for k in nodes:
        node = ap.nodes[k]
        option = node.option
        state: dict[str, Any] = {
            "ident": Fragment(state_of[k]),
            "label": lit(state_of[k]),
            "node": k,
            "option": lit(option),
            "leaf": not node.next,
            "rules": Fragment(module_ns.alloc("after_" + state_of[k])) if node.next else Fragment("None"),
        }
        if not node.next:
            said = f"{plain(option)}; the policy ends when it terminates"
            state |= {"code": [], "targets": [], "doc": Fragment("")}
            state |= {"branches": [], "leaf_outcomes": [lit(END)]}
        else:
            care = [o in node.next for o in range(agent.n_obs)]
            rules, nexts = table_rules([node.next.get(o, -1) for o in range(agent.n_obs)], agent, care)
            names = [state_of[v] if v >= 0 else "(none)" for v in nexts]
            guard = []
            if len(terminal_of[option]) < agent.n_obs:  # the option cannot end everywhere
                guard = [
                    Fragment(f"    if {stop_function[option]}(obs) == 0:"),
                    Fragment(f"        raise _cannot_terminate({lit(option)}, obs)"),
                ]
            state["code"] = guard + rules_code(rules, [f"return State.{n}" for n in names], variables)
            state["doc"] = docstring(
                f"The next state when option {text_repr(option)} (node {k}) terminates on receiving ``obs``.",
                "    ",
            )
            said = f"{plain(option)}; when it ends: {rules_text(rules, names, agent)}"
            if len(said) > 2 * (LINE_LENGTH - 6):  # more than two lines: say what it can pick
                said = f"{plain(option)}; when it ends: {_successors_text(rules, names, agent)}"
            state["targets"] = successors(rules, names)
            # the outcomes validate_spec checks: per observation (--tables), else per next state
            state["branches"] = entries(node.next, 8) if tables else state["targets"]
            state["leaf_outcomes"] = []
        if tables and not node.next:
            state["leaf_outcomes"] = [lit(labels[o]) for o in terminal_of[option]]
        inline = f"    {state_of[k]} = {k}  # {said}"
        if len(inline) <= LINE_LENGTH:
            state["above"], state["inline"] = [], Fragment("  " + comment(said))
        else:
            state["above"], state["inline"] = _comment_lines(said, "    "), Fragment("")
        state["comment"] = comment(
            f"policy node {k}: runs option {text_repr(option)}"
            + ("" if node.next else "; the policy ends when it terminates")
        )
        states.append(state)

    header = "\n".join(
        [
            f"Controller of agent {text_repr(agent.name)} in domain {text_repr(model.name)}, generated by macdec.",
            "",
            f"domain:      {plain(model.name)}",
            f"agent:       {plain(agent.name)}",
            f"value:       {_value_text(policy.value)}",
            f"horizon:     {policy.horizon} primitive steps (discount {model.discount:g})",
            f"model hash:  {model.content_hash()}",
            f"regenerate:  {command if command.isprintable() else text_repr(command)}",
            f"planner:     {planner_text(policy.planner)}",
            *_task_over_header(model),
            "",
            "Do not edit: regenerate with the command above; add --check to it to test that this file is up to date.",
            "",
            f"{len(states)} state(s), one per policy node ({ap.kind}), each running one option: ``State`` says what",
            "each does and which state follows when its option ends; "
            + (
                "the tables below it say so in full."
                if tables
                else "the functions below it are the exact rules."
            ),
            _usage(target),
        ]
    )
    typing = ["Any", "Protocol", "TypeVar"] if tables or target == "smach" else ["Protocol", "TypeVar"]
    return {
        "target": target,
        "tables": tables,
        "module": Fragment(module),
        "docstring": docstring(header),
        "typing": Fragment(", ".join(typing)),
        "domain": lit(model.name),
        "agent": lit(agent.name),
        "agent_text": Fragment(text_repr(agent.name)),
        "horizon": policy.horizon,
        "model_hash": lit(model.content_hash()),
        "variables": variables,
        "variables_reversed": list(reversed(variables)),
        "index_terms": [
            Fragment(
                ("" if j == 0 else "+ ")
                + f"list({v['cls']}).index(self.{v['field']})"
                + (f" * {v['stride']}" if v["stride"] != 1 else "")
            )
            for j, v in enumerate(variables)
        ],
        "n_obs": agent.n_obs,
        "options": options,
        "states": states,
        "start": entries(ap.start, 4) if tables else successors(start_rules, start_names),
        "start_code": start_code,
        "first_states": _tuple_lines(
            "",
            "FIRST_STATES: tuple[State, ...] = ",
            [f"State.{t['target']}" for t in successors(start_rules, start_names)],
            "",
        ),
        "successors": [
            Fragment("SUCCESSORS: dict[State, tuple[State, ...]] = {"),
            *(
                line
                for st in states
                for line in _tuple_lines(
                    "    ", f"State.{st['ident']}: ", [f"State.{t['target']}" for t in st["targets"]], ","
                )
            ),
            Fragment("}"),
        ],
        "kind": lit(ap.kind),
        **_terminal_spec(model),
        "observation_doc": docstring(
            f"One observation of agent {text_repr(agent.name)}: the value of each of its observation variables.\n\n"
            "Build one from the domain's value labels (booleans and integers are accepted for\n"
            "boolean and range variables) with ``Observation.from_values(...)``, from the enum\n"
            "members directly, or from its index in the model with ``Observation.from_index(i)``.",
            "    ",
        ),
    }


def _task_over_header(model: CompiledModel) -> list[str]:
    """The header line of a domain with ``terminal when`` (none without one, so the controllers
    of other domains stay as they were)."""
    end = model.terminal_state
    if end is None:
        return []
    return [f"task over:   when {plain(end.text)} holds (call Controller.task_over(), or see Robot)"]


def _terminal_spec(model: CompiledModel) -> dict[str, Any]:
    """What the templates print for the domain's terminal condition: ``terminal`` is its text as
    a literal, or None (then nothing about it is printed)."""
    end = model.terminal_state
    if end is None:
        return {"terminal": None}
    return {
        "terminal": lit(end.text),
        "task_over_doc": docstring(
            "The task is over: the domain's terminal condition (TERMINAL) holds, for every robot.\n\n"
            "Every option ends and the controller stops: ``over`` is then True, ``option`` None, and\n"
            "option_terminated() refuses to go on. A robot cannot see the state, so whoever can (a\n"
            "supervisor, the simulator) calls this; run() calls it when ``robot.task_over()`` is true.",
            "        ",
        ),
    }


def _usage(target: str) -> str:
    if target == "smach":
        return (
            "Use it (ROS / SMACH): ``build_state_machine(robot).execute()``, ``robot`` as described by ``Robot``.\n"
            "Needs the Python standard library only; build_state_machine() imports smach when it is called."
        )
    return (
        "Use it: ``run(robot)``, ``robot`` as described by ``Robot``; or drive a ``Controller``: ``start(obs)``\n"
        "gives the first option, ``option_terminated(obs)`` the next. Needs the Python standard library only."
    )


def _readme_spec(
    policy: Policy, model: CompiledModel, modules: list[str], target: str, command: str, tables: bool = False
) -> dict[str, Any]:
    return {
        "target": target,
        "tables": tables,
        "domain": md_code(model.name),
        "command": md_line(command),
        "fence": md_fence(command),
        "planner": md_code(planner_text(policy.planner)),
        "value": md_code(_value_text(policy.value)),
        "horizon": policy.horizon,
        "model_hash": md_code(model.content_hash()),
        "agents": [
            {"name": md_code(a.name), "file": md_code(f"{m}.py"), "module": Fragment(m)}
            for a, m in zip(model.agents, modules, strict=True)
        ],
        "first_module": Fragment(modules[0]) if modules else Fragment("agent"),
        "terminal": None if model.terminal_state is None else md_code(model.terminal_state.text),
    }


# ==================================================================================== validation
def validate_spec(spec: dict[str, Any]) -> None:
    """The state machine is well formed: unique names, every outcome mapped, every state
    reachable from the start (SMACH only logs these mistakes at run time)."""
    labels = [str(s["label"]) for s in spec["states"]]
    problems = []
    if len(set(labels)) != len(labels):
        problems.append("state names are not unique")
    if START_LABEL in labels or END in labels or HORIZON_OUTCOME in labels:
        problems.append("a state takes a reserved name")
    known = set(labels)
    for s in spec["states"]:
        outcomes = [str(b["label"]) for b in s["branches"]] + [str(x) for x in s["leaf_outcomes"]]
        if len(set(outcomes)) != len(outcomes):
            problems.append(f"state {s['label']} has duplicate outcomes")
        if not outcomes:
            problems.append(f"state {s['label']} has no outcome")
        for b in s["branches"]:
            if str(b["target_label"]) not in known:
                problems.append(f"state {s['label']} maps outcome {b['label']} to an unknown state")
    if not spec["start"]:
        problems.append("no start state")
    edges = {str(s["label"]): [str(b["target_label"]) for b in s["branches"]] for s in spec["states"]}
    seen: set[str] = set()
    queue = deque(str(b["target_label"]) for b in spec["start"])
    while queue:
        k = queue.popleft()
        if k in seen or k not in edges:
            continue
        seen.add(k)
        queue.extend(edges[k])
    unreachable = known - seen
    if unreachable:
        problems.append(f"states {sorted(unreachable)} cannot be reached")
    if problems:
        raise MacdecError(
            "codegen: invalid state machine for agent " + str(spec["agent"]) + ": " + "; ".join(problems)
        )


def check_source(source: str, filename: str, target: str) -> None:
    """Compile the generated source and check it imports nothing but the allowed modules."""
    try:
        compile(source, filename, "exec", dont_inherit=True)
        tree = ast.parse(source, filename)
    except SyntaxError as exc:  # a bug in macdec's templates, not in the user's input
        raise AssertionError(f"generated {filename} does not compile: {exc}") from exc
    allowed = ALLOWED_IMPORTS | (SMACH_IMPORTS if target == "smach" else set())
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""]
        bad = [n for n in names if n not in allowed]
        if bad:
            raise AssertionError(f"generated {filename} imports {bad}")
    if ast.get_docstring(tree) is None:
        raise AssertionError(f"generated {filename} has no module docstring")


# ==================================================================================== render
def _environment() -> Any:
    import jinja2

    return jinja2.Environment(
        loader=jinja2.FileSystemLoader(str(templates_dir())),
        undefined=jinja2.StrictUndefined,
        autoescape=False,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        finalize=_finalize,
    )


TEMPLATES = {"python": "controller.py.j2", "smach": "smach.py.j2"}
README_TEMPLATE = "controllers_README.md.j2"


def render_files(
    policy: Policy,
    model: CompiledModel,
    target: str = "python",
    command: str = DEFAULT_COMMAND,
    tables: bool = False,
) -> dict[str, str]:
    """Every output file as ``{file name: text}``, validated and compiled, nothing written;
    ``tables`` prints every table in full instead of as decision rules."""
    if target not in TARGETS:
        raise MacdecError(f"unknown codegen target {target!r} (expected one of {', '.join(TARGETS)})")
    validate_policy(policy, model)
    for ap in policy.agents:
        if (n := len(reachable_nodes(ap))) > MAX_CODEGEN_NODES:
            raise MacdecError(
                f"cannot generate the controllers: agent {text_repr(ap.agent)[:40]} has {n:,} reachable "
                f"policy nodes; at most {MAX_CODEGEN_NODES:,} are supported (one state each)"
            )
    env = _environment()
    modules = module_names(model)
    files: dict[str, str] = {}
    for i, module in enumerate(modules):
        spec = build_spec(policy, model, i, target, command, module, tables)
        validate_spec(spec)
        source = env.get_template(TEMPLATES[target]).render(spec=spec)
        check_source(source, f"{module}.py", target)
        files[f"{module}.py"] = source
    files["README.md"] = env.get_template(README_TEMPLATE).render(
        spec=_readme_spec(policy, model, modules, target, command, tables)
    )
    return files


def generate(
    policy: Policy,
    model: CompiledModel,
    out_dir: str | Path,
    target: str = "python",
    command: str = DEFAULT_COMMAND,
    tables: bool = False,
) -> list[Path]:
    """Write ``out_dir/<agent>.py`` for every agent and ``out_dir/README.md``; return the paths.

    All files are rendered, validated and compiled first, then written to a temporary folder
    inside ``out_dir`` and moved into place: an error leaves no file half-written."""
    files = render_files(policy, model, target, command, tables)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".macdec-codegen-", dir=out))
    except OSError as exc:
        raise MacdecError(f"cannot write the controllers to {out}: {exc.strerror or exc}") from None
    try:
        for name, text in files.items():
            with open(tmp / name, "w", encoding="utf-8", newline="\n") as handle:
                handle.write(text)
        paths = []
        for name in files:
            os.replace(tmp / name, out / name)
            paths.append(out / name)
    except OSError as exc:
        raise MacdecError(f"cannot write the controllers to {out}: {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return paths


# ==================================================================================== check
_HASH_LINE = re.compile(r'^MODEL_HASH = "([0-9a-f]*)"$', re.MULTILINE)


def stale_files(
    policy: Policy,
    model: CompiledModel,
    out_dir: str | Path,
    target: str = "python",
    command: str = DEFAULT_COMMAND,
    tables: bool = False,
) -> list[str]:
    """Why the controllers in ``out_dir`` are not what :func:`generate` would write now, one
    line per file (an empty list: they are up to date). A file is stale when it is missing,
    was generated for a different model (its ``MODEL_HASH``), or differs in any other way
    (another policy, target, command or macdec version)."""
    files = render_files(policy, model, target, command, tables)
    out = Path(out_dir)
    problems = []
    for name, text in files.items():
        path = out / name
        try:
            current = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            problems.append(f"{path}: missing")
            continue
        except (OSError, UnicodeDecodeError) as exc:
            problems.append(f"{path}: cannot be read ({exc})")
            continue
        if current == text:
            continue
        found = _HASH_LINE.search(current)
        if name.endswith(".py") and found is not None and found.group(1) != model.content_hash():
            problems.append(
                f"{path}: generated for a different model (model hash {found.group(1)[:12]}..., "
                f"this model is {model.content_hash()[:12]}...)"
            )
        else:
            problems.append(
                f"{path}: differs from the generated text from line {_first_difference(current, text)}"
            )
    if out.is_dir():
        for path in sorted(out.glob("*.py")):
            if path.name not in files and _looks_generated(path):
                problems.append(f"{path}: a controller this command does not generate (remove it)")
    return problems


def _looks_generated(path: Path) -> bool:
    """Whether ``path`` starts like a controller written by macdec codegen."""
    try:
        with open(path, encoding="utf-8") as handle:
            first = handle.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return first.startswith('"""Controller of agent ') and "generated by macdec" in first


def _first_difference(a: str, b: str) -> int:
    """The 1-based number of the first line where ``a`` and ``b`` differ."""
    for k, (x, y) in enumerate(zip(a.splitlines(), b.splitlines(), strict=False)):
        if x != y:
            return k + 1
    return min(len(a.splitlines()), len(b.splitlines())) + 1
