"""Exact decision rules for a function of a factored observation (what codegen prints).

A table over an agent's observation tuples (one value per observation index, mixed radix, last
variable fastest) becomes an ordered rule list: the first rule whose conditions all hold gives
the value, else the default. A condition is ``variable in {values}``. The list is

* exact: it gives the table's value on every observation where the value matters (``care``;
  by default everywhere), checked on every observation before it is returned;
* small: it reads only the fewest variables the table depends on (:func:`support`), starts
  from a decision tree with the fewest leaves over them (found greedily past a budget, for
  large tables without structure), then drops every condition and rule that first-match order
  makes redundant, trying several defaults and rule orders and keeping the shortest list;
* deterministic: ties are broken by variable order, value order and rule order, so the same
  table always gives the same rules.

Values are integer codes (``0 .. k-1``); the caller maps its own values to codes.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DONT_CARE = -1
_EXACT_SUPPORT_LIMIT = 12  # search every subset of at most this many candidate variables
_DEFAULTS_TRIED = 8  # the defaults tried: the values with the most tree leaves
_LARGE = 200  # tree leaves past which one default and one rule order are tried
_TREE_BUDGET = 4000  # distinct sub-grids the exact tree search solves before it turns greedy


@dataclass(frozen=True)
class Condition:
    """``variable in values`` (value indices, ascending; a proper, non-empty subset)."""

    var: int
    values: tuple[int, ...]


@dataclass(frozen=True)
class Rule:
    """When every condition holds (none: always), the value ``value``."""

    conditions: tuple[Condition, ...]
    value: int


@dataclass(frozen=True)
class Rules:
    """An ordered rule list: the first rule that matches gives the value, else ``default``.

    ``support`` is the variables the rules read (ascending)."""

    rules: tuple[Rule, ...]
    default: int
    support: tuple[int, ...]

    def cost(self) -> int:
        """Rules plus conditions: the measure :func:`decision_rules` keeps small."""
        return sum(1 + len(r.conditions) for r in self.rules)


# ==================================================================================== evaluation
def _coords(dims: Sequence[int]) -> np.ndarray:
    """``(len(dims), prod(dims))``: the value index of each variable at every cell."""
    if not dims:
        return np.zeros((0, 1), dtype=np.int64)
    return np.indices(tuple(dims), dtype=np.int64).reshape(len(dims), -1)


def _holds(cond: Condition, coords: np.ndarray, axis: dict[int, int]) -> np.ndarray:
    """Where ``cond`` holds, at every cell of ``coords``."""
    row = coords[axis[cond.var]]
    allowed = np.zeros(int(row.max()) + 1 if row.size else 1, dtype=bool)
    allowed[[v for v in cond.values if v < allowed.size]] = True
    return allowed[row]


def _mask(conditions: Sequence[Condition], coords: np.ndarray, axis: dict[int, int]) -> np.ndarray:
    out = np.ones(coords.shape[1], dtype=bool)
    for c in conditions:
        out &= _holds(c, coords, axis)
    return out


def evaluate(rules: Rules, dims: Sequence[int]) -> np.ndarray:
    """The code the rule list gives at every observation index (a ``prod(dims)`` array)."""
    coords = _coords(dims)
    out = np.full(coords.shape[1], rules.default, dtype=np.int64)
    free = np.ones(coords.shape[1], dtype=bool)
    axis = {k: k for k in range(len(dims))}
    for rule in rules.rules:
        hit = free & _mask(rule.conditions, coords, axis)
        out[hit] = rule.value
        free &= ~hit
    return out


# ==================================================================================== support
def _consistent(codes: np.ndarray, coords: np.ndarray, dims: Sequence[int], subset: Sequence[int]) -> bool:
    """Whether the cared-for codes are a function of the variables in ``subset``."""
    care = codes != DONT_CARE
    if not subset:
        values = codes[care]
        return bool(values.size == 0 or np.all(values == values[0]))
    key = np.ravel_multi_index(tuple(coords[k][care] for k in subset), tuple(dims[k] for k in subset))
    pairs = np.unique(key * (int(codes.max()) + 1) + codes[care])
    return bool(np.unique(pairs // (int(codes.max()) + 1)).size == pairs.size)


def support(codes: np.ndarray, dims: Sequence[int]) -> tuple[int, ...]:
    """The smallest set of variables the cared-for codes depend on (ties: the first in
    variable order); ``DONT_CARE`` cells constrain nothing."""
    if not (codes == DONT_CARE).any():  # a total function: its relevant variables, exactly
        grid = codes.reshape(tuple(dims))
        return tuple(
            k
            for k in range(len(dims))
            if dims[k] > 1 and not np.array_equal(grid, np.broadcast_to(grid.take([0], axis=k), grid.shape))
        )
    coords = _coords(dims)
    candidates = [k for k in range(len(dims)) if dims[k] > 1]
    greedy = list(candidates)
    for k in candidates:  # backward elimination: a minimal set
        trial = [j for j in greedy if j != k]
        if _consistent(codes, coords, dims, trial):
            greedy = trial
    if len(candidates) > _EXACT_SUPPORT_LIMIT:
        return tuple(greedy)
    for size in range(len(greedy)):  # a smaller set than the greedy one, if there is one
        for subset in itertools.combinations(candidates, size):
            if _consistent(codes, coords, dims, subset):
                return subset
    return tuple(greedy)


# ==================================================================================== tree
# A tree is a leaf (the code, or DONT_CARE when no cell under it matters) or a split
# (variable, ((values, subtree), ...)).
Tree = int | tuple[int, tuple[tuple[tuple[int, ...], "Tree"], ...]]


class _TreeBuilder:
    """Decision trees with the fewest leaves over a grid of codes (memoised by sub-grid).

    The search tries every split variable at every node while it has solved fewer than
    ``budget`` distinct sub-grids; past that (large tables without structure) each node takes
    the variable whose groups hold the fewest distinct codes. Either way it is deterministic."""

    def __init__(self, budget: int = _TREE_BUDGET) -> None:
        self.memo: dict[tuple[tuple[int, ...], bytes], tuple[int, Tree]] = {}
        self.budget = budget

    def build(self, grid: np.ndarray, axes: tuple[int, ...]) -> tuple[int, Tree]:
        """(number of leaves, tree) for ``grid``, whose axes are the variables ``axes``."""
        key = (axes, grid.tobytes())
        found = self.memo.get(key)
        if found is None:
            found = self._build(grid, axes)
            self.memo[key] = found
        return found

    def _build(self, grid: np.ndarray, axes: tuple[int, ...]) -> tuple[int, Tree]:
        defined = np.unique(grid[grid != DONT_CARE])
        if defined.size <= 1:
            return 1, int(defined[0]) if defined.size else DONT_CARE
        splits = []
        for j in range(len(axes)):
            groups = _groups(grid, j)
            if len(groups) == 1:  # the codes do not depend on this variable here: drop it, for free
                return self.build(groups[0][1], axes[:j] + axes[j + 1 :])
            splits.append((j, groups))
        if len(self.memo) >= self.budget:
            splits = [min(splits, key=lambda split: (_spread(split[1]), split[0]))]
        best: tuple[int, Tree] | None = None
        for j, groups in splits:
            rest = axes[:j] + axes[j + 1 :]
            children = [(values, self.build(sub, rest)) for values, sub in groups]
            leaves = sum(n for _, (n, _) in children)
            if best is None or leaves < best[0]:
                best = (leaves, (axes[j], tuple((values, tree) for values, (_, tree) in children)))
        assert best is not None  # two defined codes: some axis separates them
        return best


def _spread(groups: list[tuple[tuple[int, ...], np.ndarray]]) -> int:
    """How many leaves a split needs at least: the distinct codes in each group, summed."""
    return sum(max(1, np.unique(sub[sub != DONT_CARE]).size) for _, sub in groups)


def _groups(grid: np.ndarray, axis: int) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """The values along ``axis`` grouped by compatible sub-grids (equal where both care),
    each group with its merged sub-grid; greedy, in value order."""
    groups: list[tuple[list[int], np.ndarray]] = []
    for value in range(grid.shape[axis]):
        sub = np.array(np.take(grid, value, axis=axis))  # a 0-d array for the last axis
        for members, merged in groups:
            if np.all((merged == DONT_CARE) | (sub == DONT_CARE) | (merged == sub)):
                members.append(value)
                np.copyto(merged, sub, where=merged == DONT_CARE)
                break
        else:
            groups.append(([value], sub.copy()))
    return [(tuple(members), merged) for members, merged in groups]


def _leaves(tree: Tree, path: tuple[Condition, ...] = ()) -> list[Rule]:
    """The tree's leaves as rules (the conditions on the way down), left to right."""
    if isinstance(tree, int):
        return [Rule(path, tree)]
    var, branches = tree
    out = []
    for values, sub in branches:
        out.extend(_leaves(sub, _narrow(path, Condition(var, values))))
    return out


def _narrow(path: tuple[Condition, ...], cond: Condition) -> tuple[Condition, ...]:
    """``path`` and ``cond`` (one condition per variable, in variable order)."""
    same = [c for c in path if c.var == cond.var]
    if same:
        cond = Condition(cond.var, tuple(v for v in same[0].values if v in cond.values))
    return tuple(sorted([c for c in path if c.var != cond.var] + [cond], key=lambda c: c.var))


# ==================================================================================== simplification
class _Grid:
    """The codes over the support's grid, for checking candidate rule lists."""

    def __init__(self, codes: np.ndarray, dims: Sequence[int], variables: Sequence[int]) -> None:
        self.codes = codes
        self.coords = _coords([dims[k] for k in variables])
        self.axis = {var: j for j, var in enumerate(variables)}
        self.sizes = {var: dims[var] for var in variables}

        self.cache: dict[Condition, np.ndarray] = {}

    def mask(self, conditions: Sequence[Condition]) -> np.ndarray:
        """Where all ``conditions`` hold."""
        out = np.ones(self.codes.size, dtype=bool)
        for c in conditions:
            held = self.cache.get(c)
            if held is None:
                held = self.cache[c] = _holds(c, self.coords, self.axis)
            out &= held
        return out

    def fits(self, cells: np.ndarray, value: int) -> bool:
        """Every cared-for cell in ``cells`` has the code ``value``."""
        got = self.codes[cells]
        return bool(np.all((got == DONT_CARE) | (got == value)))


def _merge(rules: list[Rule], sizes: dict[int, int]) -> list[Rule]:
    """Rules of one value that differ in one condition only, as one rule (their union), until
    none are left; exact for disjoint rules such as a tree's leaves. The merged rule takes the
    place of the first of them."""
    changed = True
    while changed:
        changed = False
        for var in sorted(sizes):
            buckets: dict[tuple[int, tuple[Condition, ...]], list[int]] = {}
            for k, rule in enumerate(rules):
                on = [c for c in rule.conditions if c.var == var]
                if on:
                    rest = tuple(c for c in rule.conditions if c.var != var)
                    buckets.setdefault((rule.value, rest), []).append(k)
            merged: dict[int, Rule] = {}
            gone: set[int] = set()
            for (value, rest), members in buckets.items():
                if len(members) < 2:
                    continue
                values = sorted(
                    {v for k in members for c in rules[k].conditions if c.var == var for v in c.values}
                )
                cond = () if len(values) == sizes[var] else (Condition(var, tuple(values)),)
                merged[members[0]] = Rule(tuple(sorted(rest + cond, key=lambda c: c.var)), value)
                gone.update(members[1:])
            if merged:
                rules = [merged.get(k, r) for k, r in enumerate(rules) if k not in gone]
                changed = True
    return rules


def _simplify(rules: list[Rule], default: int, grid: _Grid) -> list[Rule]:
    """Drop every condition, then every rule, that the rules before it make needless
    (first match wins), keeping the list exact on the grid; in rule and variable order."""
    if not rules:
        return rules
    hits = np.array([grid.mask(r.conditions) for r in rules])  # rule x cell
    values = np.array([r.value for r in rules] + [default])
    changed = True
    while changed:
        changed = False
        n = len(rules)
        owner = np.where(hits.any(axis=0), hits.argmax(axis=0), n)  # the rule deciding each cell
        for i in range(n):
            for cond in rules[i].conditions:
                trial = tuple(c for c in rules[i].conditions if c is not cond)
                mask = grid.mask(trial)
                gained = mask & ~hits[i] & (owner > i)
                if grid.fits(gained, rules[i].value):
                    rules[i], hits[i] = Rule(trial, rules[i].value), mask
                    owner[gained] = i
                    changed = True
        i = 0
        while i < len(rules):
            n = len(rules)
            mine = owner == i
            later = hits[i + 1 :][:, mine]
            heir = np.full(later.shape[1], n)
            if later.shape[0]:
                heir = np.where(later.any(axis=0), later.argmax(axis=0) + i + 1, n)
            got = grid.codes[mine]
            if np.all((got == DONT_CARE) | (got == values[heir])):
                owner[mine] = heir
                owner[owner > i] -= 1
                del rules[i]
                hits = np.delete(hits, i, axis=0)
                values = np.delete(values, i)
                changed = True
            else:
                i += 1
    return rules


# ==================================================================================== entry point
def decision_rules(
    codes: Sequence[int] | np.ndarray, dims: Sequence[int], care: Sequence[bool] | np.ndarray | None = None
) -> Rules:
    """An exact, small, deterministic rule list for ``codes`` (one code >= 0 per observation
    index of the variables ``dims``; only the cells where ``care`` holds must be reproduced).

    The default is chosen among the values with the most leaves in the tree, for the fewest
    rules and conditions; ties go to the value that comes first in the tree."""
    table = np.asarray(codes, dtype=np.int64).copy()
    n = int(np.prod(dims)) if dims else 1
    if table.shape != (n,) or (table < 0).any():
        raise ValueError("decision_rules needs one code >= 0 per observation")
    if care is not None:
        table[~np.asarray(care, dtype=bool)] = DONT_CARE
    if not (table != DONT_CARE).any():
        raise ValueError("decision_rules: no observation to reproduce")
    variables = support(table, dims)
    grid = _project(table, dims, variables)
    _, tree = _TreeBuilder().build(grid.codes.reshape([dims[k] for k in variables]), tuple(variables))
    leaves = [leaf for leaf in _leaves(tree) if leaf.value != DONT_CARE]
    best: Rules | None = None
    large = len(leaves) > _LARGE  # a table without much structure: one candidate is enough
    for default in _defaults(leaves, grid)[: 1 if large else _DEFAULTS_TRIED]:
        base = _merge([leaf for leaf in leaves if leaf.value != default], grid.sizes)
        for order in _orders(base, grid)[: 1 if large else None]:
            rules = _simplify(list(order), default, grid)
            candidate = Rules(tuple(rules), default, tuple(variables))
            if best is None or candidate.cost() < best.cost():
                best = candidate
    assert best is not None
    got = evaluate(best, dims)
    cared = table != DONT_CARE
    if not np.array_equal(got[cared], table[cared]):  # pragma: no cover - a bug above
        raise AssertionError("decision rules are not exact")
    return best


def _project(table: np.ndarray, dims: Sequence[int], variables: Sequence[int]) -> _Grid:
    """The cared-for codes as a function on the grid of ``variables`` (others DONT_CARE)."""
    coords = _coords(dims)
    cared = table != DONT_CARE
    codes = np.full(int(np.prod([dims[k] for k in variables])) if variables else 1, DONT_CARE, np.int64)
    if variables:
        key = np.ravel_multi_index(
            tuple(coords[k][cared] for k in variables), tuple(dims[k] for k in variables)
        )
    else:
        key = np.zeros(int(cared.sum()), dtype=np.int64)
    codes[key] = table[cared]
    return _Grid(codes, dims, variables)


def _defaults(leaves: list[Rule], grid: _Grid) -> list[int]:
    """Candidate defaults: the values with the most leaves, then the most cells, then the
    first in the tree."""
    first = {leaf.value: k for k, leaf in reversed(list(enumerate(leaves)))}
    count = {v: sum(1 for leaf in leaves if leaf.value == v) for v in first}
    cells = {v: int((grid.codes == v).sum()) for v in first}
    return sorted(first, key=lambda v: (-count[v], -cells[v], first[v]))


def _orders(rules: list[Rule], grid: _Grid) -> list[list[Rule]]:
    """Rule orders to simplify: grouped by value (in order of first appearance), the most
    specific first (fewest cells: later rules can drop more conditions), and the most general
    first (guards before the cases)."""
    first: dict[int, int] = {}
    for k, r in enumerate(rules):
        first.setdefault(r.value, k)
    grouped = sorted(range(len(rules)), key=lambda k: (first[rules[k].value], k))
    size = [int(grid.mask(r.conditions).sum()) for r in rules]
    specific = sorted(range(len(rules)), key=lambda k: (size[k], k))
    general = sorted(range(len(rules)), key=lambda k: (-size[k], k))
    return [[rules[k] for k in order] for order in (grouped, specific, general)]
