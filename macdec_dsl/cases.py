"""cases: split a model's initial joint draw into its cases, to measure a policy in each.

A domain's ``init`` draws some variables jointly (the warehouse's depot contents: "the large
boxes in depot 1 and the small ones in depot 2, or the mirror image"). :func:`init_cases`
returns one :class:`InitCase` per row of that draw, each with a copy of the compiled model in
which the draw is fixed to the row and every other initial draw is kept; the probabilities of
the cases sum to one, so a policy's value is the probability-weighted sum of its values in
the cases (``macdec simulate --by`` and bench/warehouse.py simulate each case's model).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from .errors import MacdecError
from .model import CompiledModel, InitGroup


@dataclass(frozen=True)
class InitCase:
    """One row of a joint initial draw: the drawn variables' values, the row's probability,
    and the model with the draw fixed to it."""

    values: dict[str, str]
    probability: float
    model: CompiledModel

    @property
    def label(self) -> str:
        """The values, a family written once when all its members agree:
        ``small_box=in_depot2, large_box=in_depot1``."""
        families: dict[str, list[tuple[str, str]]] = {}
        for name, value in self.values.items():
            families.setdefault(name.partition("[")[0], []).append((name, value))
        parts = []
        for family, members in families.items():
            if len({v for _, v in members}) == 1 and (len(members) > 1 or members[0][0] != family):
                parts.append(f"{family}={members[0][1]}")
            else:
                parts.extend(f"{name}={value}" for name, value in members)
        return ", ".join(parts)


def init_cases(model: CompiledModel, names: Sequence[str]) -> list[InitCase]:
    """The cases of the initial draw of the variables ``names`` (variables such as ``at[r1]``,
    or whole families such as ``large_box``): one per row of the ``init`` draw they belong to,
    which may draw more variables with them (the cases then give all of its values). Raises
    :class:`MacdecError` for an unknown name, or names drawn independently of each other."""
    index = {v.name: i for i, v in enumerate(model.variables)}
    wanted: set[int] = set()
    for name in names:
        members = [i for n, i in index.items() if n == name or n.partition("[")[0] == name]
        if not members:
            raise MacdecError(f"no state variable or family named {name!r}")
        wanted.update(members)
    groups = [j for j, g in enumerate(model.init) if wanted & set(g.vars)]
    if len(groups) != 1 or not wanted <= set(model.init[groups[0]].vars):
        drawn = "; ".join(", ".join(model.variables[v].name for v in model.init[j].vars) for j in groups)
        raise MacdecError(f"{', '.join(names)} are not drawn together at the start (separate draws: {drawn})")
    j = groups[0]
    group = model.init[j]
    cases = []
    for row, p in group.table:
        fixed = InitGroup(vars=list(group.vars), table=[(list(row), 1.0)])
        init = [fixed if k == j else g for k, g in enumerate(model.init)]
        values = {
            model.variables[v].name: model.variables[v].values[x]
            for v, x in zip(group.vars, row, strict=True)
        }
        cases.append(InitCase(values, float(p), model.model_copy(update={"init": init})))
    return cases
