"""flat_to_model: a :class:`FlatModel` as a :class:`~macdec_dsl.model.CompiledModel`.

A Dec-POMDP is the MacDec-POMDP whose options are its primitive actions, each running for
one step. The compiled model has

* one state variable ``state`` (an enum whose value labels are the file's state names);
* per agent: its actions (labels as in the file), one observation variable ``obs`` with the
  file's observation names, and one primitive option per action (initiation everywhere, the
  action for every observation, termination probability 1 after every observation);
* the tensors as dense tables ``T`` (S, JA, S'), ``O`` (JA, S', JO), ``R`` (S, JA) and
  ``b0`` (S) in ``model.tables`` (nested lists), used by IR nodes:

  - dynamics: one rule ``dynamics`` with one unguarded effect
    ``state := ["dtab", "T", [["s", 0], JA]]``;
  - observations: one joint :class:`ObsFunction` over every agent's ``obs`` (members
    ``[(0, 0), (1, 0), ...]``, joint index last agent fastest) with value
    ``["dtab", "O", [JA, ["n", 0]]]``;
  - reward: one term ``["tab", "R", [["s", 0], JA]]``;

  where ``JA`` is the joint action index ``(...(aidx0 * |A1| + aidx1) * |A2| + ...)``.
* initial state: one :class:`InitGroup` over ``state`` with the support of ``b0``.

Initial observation: a Dec-POMDP has none (agents act first, then observe). The model needs
one at t = 0, so ``ObsFunction.initial`` is the constant ``["c", 0]``: joint observation 0,
i.e. every agent starts having "observed" its observation 0. Since it is the same in every
state it carries no information, which is exactly the Dec-POMDP semantics.

Names: the file's names are kept as labels (state values, action and observation names);
where the model needs identifiers (agent names, option names) they are sanitized
(``open-left`` -> ``open_left``) and made unique.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Any

from ..model import (
    Agent,
    Branch,
    Clause,
    CompiledModel,
    Effect,
    InitGroup,
    ObsCase,
    ObsFunction,
    ObsVariable,
    Option,
    RewardTerm,
    RuleEffects,
    Variable,
    Write,
)
from .flat import FlatModel
from .read import load_dpomdp_text, parse_dpomdp

__all__ = ["dpomdp_to_model", "flat_to_model", "identifier", "joint_action_ir"]


def identifier(name: str, taken: set[str] | None = None) -> str:
    """``name`` as an identifier (``[A-Za-z_][A-Za-z0-9_]*``), unique within ``taken``."""
    ident = re.sub(r"\W", "_", name, flags=re.ASCII) or "_"
    if ident[0].isdigit():
        ident = f"_{ident}"
    if taken is not None:
        base, k = ident, 2
        while ident in taken:
            ident = f"{base}_{k}"
            k += 1
        taken.add(ident)
    return ident


def joint_action_ir(n_actions: tuple[int, ...]) -> list[Any]:
    """IR of the joint action index, last agent fastest (Horner form)."""
    ir: list[Any] = ["aidx", 0]
    for i, n in enumerate(n_actions[1:], start=1):
        ir = ["+", ["*", ir, ["c", n]], ["aidx", i]]
    return ir


def flat_to_model(
    flat: FlatModel,
    name: str,
    source_text: str,
    horizon: int = 2,
    source: str | None = None,
    as_lists: bool = True,
) -> CompiledModel:
    """The compiled model of ``flat`` (see the module docstring).

    ``source_text`` is the text the model was read from (its sha256 becomes
    ``source_hash``); ``source`` names it (default ``<name>.dpomdp``). ``horizon`` counts
    decision steps (a ``.dpomdp`` file has none of its own).

    ``as_lists=False`` stores the tables as the (read-only) numpy arrays of ``flat`` instead
    of nested lists: no copy, which matters for big files (fireFighting_2_4_3's T has 65 M
    entries: ~3 GB and ~15 s as lists), but such a model cannot be dumped to JSON.
    """
    if horizon < 1:
        raise ValueError("horizon must be at least 1")
    ja_ir = joint_action_ir(flat.n_actions)
    taken_agents: set[str] = set()
    agents = []
    for i, agent in enumerate(flat.agents):
        n_obs = flat.n_observations[i]
        every = list(range(n_obs))
        taken_options: set[str] = set()
        options = [
            Option(
                name=identifier(action, taken_options),
                primitive=True,
                init=[True] * n_obs,
                action=[a] * n_obs,
                stop=[1.0] * n_obs,
                terminal=every,
            )
            for a, action in enumerate(flat.actions[i])
        ]
        agents.append(
            Agent(
                name=identifier(agent, taken_agents),
                actions=list(flat.actions[i]),
                observations=[ObsVariable(name="obs", values=list(flat.observations[i]))],
                options=options,
            )
        )
    dynamics = Effect(
        clauses=[
            Clause(
                guard=None,
                branches=[
                    Branch(prob=["c", 1.0], writes=[Write(var=0, value=["dtab", "T", [["s", 0], ja_ir]])])
                ],
            )
        ]
    )
    observe = ObsFunction(
        members=[(i, 0) for i in range(flat.n_agents)],
        cases=[ObsCase(cond=None, value=["dtab", "O", [ja_ir, ["n", 0]]])],
        initial=["c", 0],
    )
    b0 = flat.b0.tolist()
    return CompiledModel(
        name=name,
        source=source if source is not None else f"{name}.dpomdp",
        source_hash=hashlib.sha256(source_text.encode("utf-8")).hexdigest(),
        horizon=horizon,
        discount=flat.discount,
        variables=[Variable(name="state", family="state", values=list(flat.states), kind="enum")],
        agents=agents,
        init=[InitGroup(vars=[0], table=[([s], p) for s, p in enumerate(b0) if p > 0.0])],
        action_effects=[],
        rules=[RuleEffects(name="dynamics", effects=[dynamics])],
        observations=[observe],
        rewards=[RewardTerm(name="R", value=["tab", "R", [["s", 0], ja_ir]])],
        tables=(
            {"T": flat.T.tolist(), "O": flat.O.tolist(), "R": flat.R.tolist(), "b0": b0}
            if as_lists
            else {"T": flat.T, "O": flat.O, "R": flat.R, "b0": flat.b0}
        ),
    )


def dpomdp_to_model(
    source: str | os.PathLike[str], horizon: int = 2, name: str | None = None, as_lists: bool = True
) -> CompiledModel:
    """Read a ``.dpomdp`` file (``.gz`` too) and compile it; ``name`` defaults to the file stem."""
    text, file = load_dpomdp_text(source)
    flat = parse_dpomdp(text, file)
    if name is None:
        name = identifier(re.sub(r"(\.dpomdp)?(\.gz)?$", "", Path(file).name))
    return flat_to_model(flat, name, text, horizon=horizon, source=file, as_lists=as_lists)
