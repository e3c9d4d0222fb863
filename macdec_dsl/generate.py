"""codegen: one stand-alone Python controller per robot, from a policy and its compiled model.

``generate(policy, model, out_dir)`` writes ``out_dir/<agent>.py`` for every agent plus a
``README.md`` saying how to wire them. The generated modules depend on the Python standard
library only (the ``smach`` flavour imports ``smach`` when its machine is built, not on import).

How it is made safe and reproducible:

* :func:`build_spec` computes a plain spec (dicts, lists, ints and :class:`Fragment` strings)
  from the policy and the model; the jinja2 templates in ``codegen/`` only lay it out.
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
import keyword
import math
import os
import re
import shutil
import sys
import tempfile
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .errors import MacdecError
from .model import Agent, CompiledModel
from .policy import AgentPolicy, Policy, validate_policy
from .resources import templates_dir

Target = Literal["python", "smach"]
TARGETS: tuple[str, ...] = ("python", "smach")
DEFAULT_COMMAND = "macdec codegen POLICY --model MODEL -o controllers"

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
STATE_RESERVED = MEMBER_RESERVED | {"START", "end", "horizon"}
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


def _planner_text(planner: dict[str, Any]) -> str:
    if not planner:
        return "unknown"
    name = str(planner.get("name", "unknown"))
    rest = [f"{k}={v}" for k, v in planner.items() if k != "name"]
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


def _function_spec(
    kind: str, values: Sequence[Any], agent: Agent, var_specs: list[dict[str, Any]], skip: Any = None
) -> dict[str, Any]:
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


def build_spec(
    policy: Policy, model: CompiledModel, agent_index: int, target: str, command: str, module: str
) -> dict[str, Any]:
    """The plain data a template lays out for one agent (see the module docstring)."""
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

    def obs_literal(index: int) -> Fragment:
        values = _decode(agent, index)
        args = ", ".join(
            f"{v['field']}={v['cls']}.{v['members'][k]['ident']}"
            for v, k in zip(variables, values, strict=True)
        )
        return Fragment(f"Observation({args})")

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

    def obs_label(index: int) -> str:
        values = _decode(agent, index)
        return (
            ", ".join(f"{v.name}={v.values[k]}" for v, k in zip(agent.observations, values, strict=True))
            or "()"
        )

    # options: three plain functions each, from the model's tables
    options: list[dict[str, Any]] = []
    option_ident: dict[str, str] = {}
    for opt in agent.options:
        stem = module_ns.alloc(ident(opt.name, "option"), tuple(SUFFIXES.values()))
        option_ident[opt.name] = stem
        n_terminal = len(opt.terminal)
        functions = {
            "applicable": _function_spec("applicable", opt.init, agent, variables),
            "action": _function_spec("action", opt.action, agent, variables, skip=-1),
            "stop": _function_spec("stop", opt.stop, agent, variables),
        }
        what = {
            "applicable": f"Whether option {text_repr(opt.name)} may start under ``obs`` (its initiation set).",
            "action": f"The primitive action option {text_repr(opt.name)} takes under ``obs``.",
            "stop": f"Probability that option {text_repr(opt.name)} terminates on receiving ``obs`` after a step.",
        }
        for key, fn in functions.items():
            depends = fn["depends"]
            text = what[key]
            if depends:
                text += "\n\nDepends on " + ", ".join(text_repr(d) for d in depends) + "."
            elif fn["constant"]:
                text += "\n\nThe same under every observation."
            fn["doc"] = docstring(text, "    ")
            fn["kind"] = key
            fn["name"] = Fragment(stem + SUFFIXES[key])
            fn["table"] = Fragment("_" + stem + SUFFIXES[key] + "_table")
            fn["rtype"] = Fragment(RETURN_TYPES[key])
        options.append(
            {
                "name": lit(opt.name),
                "ident": Fragment(stem),
                "primitive": opt.primitive,
                "comment": comment(
                    f"option {text_repr(opt.name)}"
                    + (" (a primitive action)" if opt.primitive else "")
                    + f": terminates under {n_terminal} of {agent.n_obs} observations"
                ),
                "functions": list(functions.values()),
                **functions,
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
    terminal_of = {o.name: o.terminal for o in agent.options}
    labels = {o: obs_label(o) for o in range(agent.n_obs)}
    if len(set(labels.values())) != len(labels):
        raise MacdecError(
            f"agent {agent.name}: two observations have the same description; rename their values"
        )
    states = []
    for k in nodes:
        node = ap.nodes[k]
        branches = [
            {
                "obs": obs_literal(o),
                "entry": obs_entry(o, f"State.{state_of[c]}", 8),
                "target": Fragment(state_of[c]),
                "label": lit(labels[o]),
                "target_label": lit(state_of[c]),
            }
            for o, c in sorted(node.next.items())
        ]
        leaf_outcomes = [] if node.next else [lit(labels[o]) for o in terminal_of[node.option]]
        states.append(
            {
                "ident": Fragment(state_of[k]),
                "label": lit(state_of[k]),
                "node": k,
                "option": lit(node.option),
                "comment": comment(
                    f"policy node {k}: runs option {text_repr(node.option)}"
                    + ("" if node.next else "; the policy ends when it terminates")
                ),
                "branches": branches,
                "leaf": not node.next,
                "leaf_outcomes": leaf_outcomes,
            }
        )
    start = [
        {
            "obs": obs_literal(o),
            "entry": obs_entry(o, f"State.{state_of[n]}", 4),
            "target": Fragment(state_of[n]),
            "label": lit(labels[o]),
            "target_label": lit(state_of[n]),
        }
        for o, n in sorted(ap.start.items())
    ]

    header = "\n".join(
        [
            f"Controller of agent {text_repr(agent.name)} in domain {text_repr(model.name)}, generated by macdec.",
            "",
            f"domain:      {plain(model.name)}",
            f"agent:       {plain(agent.name)}",
            f"planner:     {_planner_text(policy.planner)}",
            f"value:       {_value_text(policy.value)}",
            f"horizon:     {policy.horizon} primitive steps (discount {model.discount:g})",
            f"model hash:  {model.content_hash()}",
            f"regenerate:  {command if command.isprintable() else text_repr(command)}",
            "",
            "Do not edit: regenerate with the command above. This module needs the Python standard library only"
            + (";\nbuild_state_machine() imports smach when it is called." if target == "smach" else "."),
            "",
            f"Policy: {len(states)} state(s), one per policy node ({ap.kind}), each running one option; "
            f"{len(agent.options)} option(s),",
            f"{len(agent.observations)} observation variable(s), {agent.n_obs} observation(s).",
        ]
    )
    return {
        "target": target,
        "module": Fragment(module),
        "docstring": docstring(header + "\n" + _usage(target)),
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
        "start": start,
        "kind": lit(ap.kind),
        "observation_doc": docstring(
            f"One observation of agent {text_repr(agent.name)}: the value of each of its observation variables.\n\n"
            "Build one from the domain's value labels (booleans and integers are accepted for\n"
            "boolean and range variables) with ``Observation.from_values(...)``, from the enum\n"
            "members directly, or from its index in the model with ``Observation.from_index(i)``.",
            "    ",
        ),
    }


def _usage(target: str) -> str:
    if target == "smach":
        return "\n".join(
            [
                "",
                "Use it (ROS / SMACH): ``build_state_machine(robot).execute()``, where ``robot`` is the",
                "interface described by ``Robot`` (observe, execute one primitive action, and optionally",
                "run_option for the robot's own option controllers).",
            ]
        )
    return "\n".join(
        [
            "",
            "Use it: ``run(robot)`` runs the policy on a robot that provides the ``Robot`` interface",
            "(observe, execute one primitive action, and optionally run_option for its own option",
            "controllers). Or drive the ``Controller`` yourself::",
            "",
            "    controller = Controller()",
            "    option = controller.start(initial_observation)",
            "    while option is not None:",
            "        ...  # run the option: OPTIONS[option].action(obs) each step, until it terminates",
            "        option = controller.option_terminated(observation_at_termination)",
        ]
    )


def _readme_spec(
    policy: Policy, model: CompiledModel, modules: list[str], target: str, command: str
) -> dict[str, Any]:
    return {
        "target": target,
        "domain": md_code(model.name),
        "command": md_line(command),
        "fence": md_fence(command),
        "planner": md_code(_planner_text(policy.planner)),
        "value": md_code(_value_text(policy.value)),
        "horizon": policy.horizon,
        "model_hash": md_code(model.content_hash()),
        "agents": [
            {"name": md_code(a.name), "file": md_code(f"{m}.py"), "module": Fragment(m)}
            for a, m in zip(model.agents, modules, strict=True)
        ],
        "first_module": Fragment(modules[0]) if modules else Fragment("agent"),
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
    policy: Policy, model: CompiledModel, target: str = "python", command: str = DEFAULT_COMMAND
) -> dict[str, str]:
    """Every output file as ``{file name: text}``, validated and compiled, nothing written."""
    if target not in TARGETS:
        raise MacdecError(f"unknown codegen target {target!r} (expected one of {', '.join(TARGETS)})")
    validate_policy(policy, model)
    env = _environment()
    modules = module_names(model)
    files: dict[str, str] = {}
    for i, module in enumerate(modules):
        spec = build_spec(policy, model, i, target, command, module)
        validate_spec(spec)
        source = env.get_template(TEMPLATES[target]).render(spec=spec)
        check_source(source, f"{module}.py", target)
        files[f"{module}.py"] = source
    files["README.md"] = env.get_template(README_TEMPLATE).render(
        spec=_readme_spec(policy, model, modules, target, command)
    )
    return files


def generate(
    policy: Policy,
    model: CompiledModel,
    out_dir: str | Path,
    target: str = "python",
    command: str = DEFAULT_COMMAND,
) -> list[Path]:
    """Write ``out_dir/<agent>.py`` for every agent and ``out_dir/README.md``; return the paths.

    All files are rendered, validated and compiled first, then written to a temporary folder
    inside ``out_dir`` and moved into place: an error leaves no file half-written."""
    files = render_files(policy, model, target, command)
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
