"""Semantics of the numeric engine on small inline programs: write resolution (rules override
agents, equal writes agree, different writes conflict), domain checks, dynamic family reads,
exact branch probabilities, initial observations, joint rules, and sampling vs. expansion.

Every test asserts exact values (transition rows, tensor entries), not only that code ran.
"""

from __future__ import annotations

import numpy as np
import pytest

from macdec_dsl import engine
from macdec_dsl.check import run_checks
from macdec_dsl.flat import flat_tensors
from macdec_dsl.load import load_text
from macdec_dsl.lower import compile_program
from macdec_dsl.model import CompiledModel


def build(src: str, reachable: str | None = None) -> CompiledModel:
    """Check and compile ``src``. The models about runtime errors (write conflicts, values out
    of range) name the one the checker's search must report (``reachable``); the others must
    check clean."""
    loaded = load_text(src)
    assert [d.message for d in run_checks(loaded)] == ([] if reachable is None else [reachable])
    return compile_program(loaded)


WRITES_CONFLICT = "conflicting writes to 'x' in one step: a1:maybe and a2:one write different values"
RULES_CONFLICT = "conflicting writes to 'x' in one step: rule low and rule high write different values"
RANGES_ERROR = "value -1 written to 'x' is outside its domain 0..3 (in a1:down)"


def act(model: CompiledModel, *names: str) -> np.ndarray:
    """One joint-action row from per-agent action labels."""
    return np.array([[model.agents[i].actions.index(n) for i, n in enumerate(names)]], dtype=np.int64)


def state(model: CompiledModel, **values: int | str) -> np.ndarray:
    """One state row; ranges given by number, enums/bools by label; unnamed variables 0."""
    row = np.zeros((1, len(model.variables)), dtype=np.int64)
    for name, value in values.items():
        var = model.var_index(name)
        v = model.variables[var]
        row[0, var] = int(value) - v.offset if v.kind == "range" else v.values.index(str(value))
    return row


def exact(model: CompiledModel, s: np.ndarray, a: np.ndarray) -> dict[tuple[int, ...], float]:
    """P(s' | s, a) as {next state (stored values): probability}, merged over branches."""
    parent, nxt, weight = engine.Engine(model).transition(s, a, engine.Expander())
    assert (parent == 0).all()
    out: dict[tuple[int, ...], float] = {}
    for row, w in zip(nxt, weight, strict=True):
        key = tuple(int(x) for x in row)
        out[key] = out.get(key, 0.0) + float(w)
    return out


# ============================================================================ write resolution
WRITES = """
domain writes;
agents a1, a2;
type V = 0..3;
state x : V;
init x = 0;
action one { x := 1; }
action two { x := 2; }
action idle;
action maybe { { 0.25 -> x := 3; 0.75 -> skip; } }
// the rule fires when a2 idles: it overrides a1's write
rule force { when does(a2, idle) and x == 0 -> x := 3; }
observe o : bool = true;
reward r: 0;
"""


def test_rule_overrides_an_agents_write() -> None:
    m = build(WRITES, WRITES_CONFLICT)
    assert exact(m, state(m, x=0), act(m, "one", "idle")) == {(3,): 1.0}
    assert exact(m, state(m, x=0), act(m, "two", "idle")) == {(3,): 1.0}
    # the rule's guard fails (x != 0): a1's own write stands
    assert exact(m, state(m, x=2), act(m, "one", "idle")) == {(1,): 1.0}


def test_two_agents_writing_the_same_value_agree() -> None:
    m = build(WRITES, WRITES_CONFLICT)
    assert exact(m, state(m, x=0), act(m, "one", "one")) == {(1,): 1.0}
    assert exact(m, state(m, x=3), act(m, "two", "two")) == {(2,): 1.0}
    # an agent writing nothing (idle) leaves the other's write alone (the rule needs x == 0)
    assert exact(m, state(m, x=1), act(m, "two", "idle")) == {(2,): 1.0}


def test_different_values_raise_conflict_error() -> None:
    m = build(WRITES, WRITES_CONFLICT)
    e = engine.Engine(m)
    with pytest.raises(engine.ConflictError, match=r"conflicting writes to 'x'.*a1:one.*a2:two") as info:
        e.transition(state(m, x=1), act(m, "one", "two"), engine.Expander())
    assert info.value.row == 0
    # a conflict in one branch only is still a conflict (the exact expansion visits it)
    with pytest.raises(engine.ConflictError):
        e.transition(state(m, x=1), act(m, "one", "maybe"), engine.Expander())
    # the flat-tensor builder reports it too
    with pytest.raises(engine.ConflictError):
        flat_tensors(m)


def test_branch_conflicts_surface_only_when_drawn() -> None:
    m = build(WRITES, WRITES_CONFLICT)
    e = engine.Engine(m)
    rows = 64
    s = np.repeat(state(m, x=1), rows, axis=0)
    a = np.repeat(act(m, "one", "maybe"), rows, axis=0)
    # with this seed some of the 64 rows draw a2's write of 3: a conflict
    with pytest.raises(engine.ConflictError) as info:
        e.transition(s, a, engine.Sampler(np.random.default_rng(0)))
    assert 0 <= info.value.row < rows
    # both writers are named, whichever row the conflict is on (not only a writer's first row)
    assert info.value.writers == ("a1:one", "a2:maybe")
    assert info.value.var == m.variables.index(next(v for v in m.variables if v.name == "x"))


RULES = """
domain rules;
agents a1, a2;
state x : 0..3;
init x = 0;
action go;
action halt;
rule low { when does(a1, go) -> x := 1; }
rule high { when does(a2, go) -> x := 2; }
rule also_low { when does(a2, halt) -> x := 1; }
observe o : bool = true;
reward r: 0;
"""


def test_rules_writing_different_values_conflict_and_equal_ones_agree() -> None:
    m = build(RULES, RULES_CONFLICT)
    e = engine.Engine(m)
    assert exact(m, state(m, x=0), act(m, "go", "halt")) == {(1,): 1.0}  # low and also_low agree
    assert exact(m, state(m, x=0), act(m, "halt", "go")) == {(2,): 1.0}
    with pytest.raises(engine.ConflictError, match="rule low and rule high"):
        e.transition(state(m, x=0), act(m, "go", "go"), engine.Expander())


def test_a_rule_branch_that_skips_does_not_override() -> None:
    """The override applies to what the drawn outcome of a rule writes: a 'skip' outcome
    writes nothing, so the agents' writes stand in that outcome."""
    m = build("""
domain partial; agents a1;
state x : 0..3; init x = 0;
action one { x := 1; }
rule sometimes { when does(a1, one) { 0.25 -> x := 2; 0.75 -> skip; } }
observe o : bool = true;
reward r: 0;
""")
    assert exact(m, state(m, x=0), act(m, "one")) == {(2,): 0.25, (1,): 0.75}


# ============================================================================ domains of values
RANGES = """
domain ranges; agents a1;
type V = 0..3;
state x : V; init x = 0;
action up { x := x + 1; }
action safe_up { when x < 3 -> x := x + 1; }
action down { x := x - 1; }
observe o : bool = true;
reward r: 0;
"""


def test_a_write_outside_the_range_raises() -> None:
    m = build(RANGES, RANGES_ERROR)
    e = engine.Engine(m)
    assert exact(m, state(m, x=2), act(m, "up")) == {(3,): 1.0}
    with pytest.raises(engine.RangeError, match=r"value 4 written to 'x' is outside its domain 0\.\.3"):
        e.transition(state(m, x=3), act(m, "up"), engine.Expander())
    with pytest.raises(engine.RangeError, match="value -1"):
        e.transition(state(m, x=0), act(m, "down"), engine.Sampler(np.random.default_rng(0)))
    # guarded: no write at x = 3, so no error
    assert exact(m, state(m, x=3), act(m, "safe_up")) == {(3,): 1.0}
    with pytest.raises(engine.RangeError):
        flat_tensors(m)


def test_a_distribution_write_outside_the_range_raises() -> None:
    m = build(
        """
domain dist_range; agents a1;
state x : 0..3; init x = 0;
action up { x := {x + 1: 0.5, x: 0.5}; }
observe o : bool = true;
reward r: 0;
""",
        "value 4 written to 'x' is outside its domain 0..3 (in a1:up)",
    )
    e = engine.Engine(m)
    assert exact(m, state(m, x=1), act(m, "up")) == {(2,): 0.5, (1,): 0.5}
    with pytest.raises(engine.RangeError, match=r"value 4 written to 'x' is outside its domain 0\.\.3"):
        e.transition(state(m, x=3), act(m, "up"), engine.Expander())
    rows = np.repeat(state(m, x=3), 64, axis=0)
    with pytest.raises(engine.RangeError, match=r"value 4 written to 'x'") as info:
        e.transition(rows, np.repeat(act(m, "up"), 64, axis=0), engine.Sampler(np.random.default_rng(0)))
    assert info.value.value == 4 and 0 <= info.value.row < 64


# Bug found while writing these tests: distribution values (in writes and observation cases)
# are range-checked on every row of the batch, also where the guard / case does not apply.
GUARDED_DIST = """
domain guarded_dist; agents a1;
state x : 0..3; init x = 0;
action up { when x < 3 -> x := {x + 1: 0.5, x: 0.5}; }
observe o : bool = true;
reward r: 0;
"""
GUARDED_OBS = """
domain guarded_obs; agents a1;
type V = 0..3;
state x : V; init x = 0;
action idle;
observe o : V { when x < 3 -> x + 1; else -> 0; }
reward r: 0;
"""


def test_guarded_distribution_write_is_checked_only_where_it_applies() -> None:
    m = build(GUARDED_DIST)
    # a batch where the guard holds in one row (x = 2) and not in the other (x = 3)
    s = np.array([[2], [3]])
    parent, nxt, weight = engine.Engine(m).transition(s, np.zeros((2, 1), dtype=np.int64), engine.Expander())
    got = sorted(zip(parent.tolist(), nxt[:, 0].tolist(), weight.tolist(), strict=True))
    assert got == [(0, 2, 0.5), (0, 3, 0.5), (1, 3, 1.0)]


def test_observation_case_is_checked_only_where_it_applies() -> None:
    m = build(GUARDED_OBS)
    obs = engine.Engine(m).observation_matrix(np.array([[2], [3]]), np.array([[0], [0]]))
    assert obs.tolist() == [[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0]]


# ============================================================================ dynamic reads
GATHER = """
domain gather;
agents a1, a2;
type Box = {b1, b2, b3};
type Loc = {l1, l2, l3};
state held[agents] : Box;
state pos[Box] : Loc;
state seen[agents] : Loc;
init held[a1] = b2;
init held[a2] = b3;
init pos = l1;
init pos[b2] = l2;
init pos[b3] = l3;
init seen = l1;
action look { seen[self] := pos[held[self]]; }   // a gather: the index is a state variable
action swap { held[self] := if held[self] == b1 then b2 else b1; }
rule far { when count(a in agents: pos[held[a]] == l3) >= 1 and does(a1, swap) and does(a2, swap)
           -> pos[b1] := l3; }
observe mine : Loc = pos[held[self]];
reward r: 0;
"""


def test_dynamic_family_index_reads() -> None:
    m = build(GATHER)
    s0 = engine.Engine(m).initial_support()
    assert s0 is not None and s0[1].tolist() == [1.0]
    s = s0[0]
    names = [v.name for v in m.variables]
    assert names == ["held[a1]", "held[a2]", "pos[b1]", "pos[b2]", "pos[b3]", "seen[a1]", "seen[a2]"]
    # both look: a1 reads pos[b2] = l2, a2 reads pos[b3] = l3
    assert exact(m, s, act(m, "look", "look")) == {(1, 2, 0, 1, 2, 1, 2): 1.0}
    # a different holding: a1 holds b1 (at l1) now, a2 still b3
    s2 = s.copy()
    s2[0, 0] = 0
    assert exact(m, s2, act(m, "look", "look")) == {(0, 2, 0, 1, 2, 0, 2): 1.0}
    # the gather in a rule's count(): a2 holds b3 at l3, so 'far' fires and moves b1
    assert exact(m, s, act(m, "swap", "swap")) == {(0, 0, 2, 1, 2, 0, 0): 1.0}
    # ... and in an observation: a1 observes l2, a2 observes l3 (joint index l2 * 3 + l3)
    obs = engine.Engine(m).observation_matrix(s, act(m, "look", "look"))
    assert np.flatnonzero(obs[0]).tolist() == [1 * 3 + 2] and obs[0, 5] == 1.0


# ============================================================================ exact branches
BRANCHES = """
domain branches;
agents a1;
type V = 0..3;
state x : V;
state lit : bool;
init x = 0;
init lit = false;
action step {
  when x < 2 { 0.7 -> x := x + 1; 0.3 -> skip; }
  else when x == 2 -> x := {0: 0.25, 3: 0.75};
  else -> skip;
  { 0.5 -> lit := not lit; 0.5 -> skip; }
}
action reset { x := 0, lit := false; }
observe o : bool = true;
reward r: 0;
"""


def branches_T() -> np.ndarray:
    """The exact T[s, step, s'] of BRANCHES, by hand: s = x * 2 + lit."""
    x_next = {0: {0: 0.3, 1: 0.7}, 1: {1: 0.3, 2: 0.7}, 2: {0: 0.25, 3: 0.75}, 3: {3: 1.0}}
    T = np.zeros((8, 8))
    for x in range(4):
        for lit in (0, 1):
            for x2, px in x_next[x].items():
                for lit2, pl in ((lit, 0.5), (1 - lit, 0.5)):
                    T[x * 2 + lit, x2 * 2 + lit2] += px * pl
    return T


def test_guarded_probabilistic_branches_give_exact_T() -> None:
    m = build(BRANCHES)
    flat = flat_tensors(m)
    assert flat.T.shape == (8, 2, 8)
    np.testing.assert_allclose(flat.T[:, 0, :], branches_T(), rtol=0, atol=1e-15)
    reset = np.zeros((8, 8))
    reset[:, 0] = 1.0
    np.testing.assert_array_equal(flat.T[:, 1, :], reset)
    assert flat.T[2 * 2 + 0, 0, 3 * 2 + 1] == 0.75 * 0.5  # x=2 -> 3 (0.75), lit flips (0.5)
    assert flat.b0.tolist() == [1.0] + [0.0] * 7


def test_sampled_transitions_match_exact_probabilities() -> None:
    m = build(BRANCHES)
    e = engine.Engine(m)
    T = branches_T()
    n = 20_000
    for x, lit in ((0, 0), (1, 1), (2, 0)):
        s = np.repeat(np.array([[x, lit]]), n, axis=0)
        a = np.zeros((n, 1), dtype=np.int64)
        parent, nxt, weight = e.transition(s, a, engine.Sampler(np.random.default_rng(0)))
        assert parent.tolist() == list(range(n)) and (weight == 1.0).all()
        freq = np.bincount(nxt[:, 0] * 2 + nxt[:, 1], minlength=8) / n
        assert np.abs(freq - T[x * 2 + lit]).max() < 0.015  # > 4 standard errors
        assert set(np.flatnonzero(freq)) <= set(np.flatnonzero(T[x * 2 + lit]))


# ============================================================================ observations
TIGER_OBS = """
domain tiger_obs;
agents a1, a2;
type Side = {left, right};
state tiger : Side;
init tiger ~ uniform;
action listen;
action open(door in Side);
observe hear : Side {
  initially -> left;
  when forall(a in agents: does(a, listen)) and tiger == left -> {left: 0.85, right: 0.15};
  when forall(a in agents: does(a, listen)) -> {left: 0.15, right: 0.85};
  else -> uniform;
}
observe creak : bool {
  when does(self, open(_)) -> true;
  else -> {true: 0.2, false: 0.8};
}
reward r: 0;
"""


def test_observation_initially_case_and_t0_without_action() -> None:
    m = build(TIGER_OBS)
    e = engine.Engine(m)
    s0 = np.array([[0], [1]])  # tiger left, tiger right
    none = np.full((2, 2), -1)
    O0 = e.observation_matrix(s0, none, initial=True).reshape(
        2, 2, 2, 2, 2
    )  # (row, hear1, creak1, hear2, creak2)
    # hear: 'initially -> left' whatever the tiger; creak: no 'initially', so its cases on s0
    # with no action: does() is false, the else case applies
    for row in range(2):
        assert O0[row, 1].sum() == 0.0 and O0[row, :, :, 1].sum() == 0.0
        np.testing.assert_allclose(O0[row, 0, :, 0, :], [[0.64, 0.16], [0.16, 0.04]], rtol=0, atol=1e-15)
    # after a step the cases apply: both listen, tiger left
    O1 = e.observation_matrix(s0[:1], act(m, "listen", "listen")).reshape(2, 2, 2, 2)
    assert O1[:, 0, :, 0] == pytest.approx(
        np.array([[0.85 * 0.85, 0.85 * 0.15], [0.15 * 0.85, 0.15 * 0.15]]) * 0.64
    )
    # a1 opens: its creak is certain, a2's is not; hear is uniform
    O2 = e.observation_matrix(s0[:1], act(m, "open(left)", "listen")).reshape(2, 2, 2, 2)
    assert O2[0, 1, 0, 1] == pytest.approx(0.25 * 1.0 * 0.2)
    assert O2[:, 0].sum() == 0.0


# ============================================================================ joint rules
PUSH = """
domain push;
agents a1, a2, a3;
type Cell = 0..3;
state box : Cell;
init box = 0;
action push;
action idle;
// a large box: moves (w.p. 0.9) only when at least two agents push it
rule heavy {
  when count(a in agents: does(a, push)) >= 2 { 0.9 -> box := min(box + 1, 3); 0.1 -> skip; }
}
// and three pushers never fail on the last step
rule finish { when forall(a in agents: does(a, push)) and box == 2 -> box := 3; }
observe moved : bool = exists(a in agents: does(a, push)) and box > 0;
reward effort: -count(a in agents: does(a, push));
"""


def test_joint_rule_counts_pushers() -> None:
    m = build(PUSH)
    flat = flat_tensors(m)
    assert flat.T.shape == (4, 8, 4)
    for ja in range(8):
        pushers = bin(7 - ja).count("1")  # action 0 = push, 1 = idle; a3 fastest
        for box in range(4):
            row = flat.T[box, ja]
            if pushers < 2 or box == 3:
                assert row[box] == 1.0
            elif pushers == 3 and box == 2:
                assert row[3] == 1.0  # 'finish' and 'heavy' agree on 3 ('heavy' may also skip)
            else:
                assert row[box + 1] == pytest.approx(0.9) and row[box] == pytest.approx(0.1)
        assert flat.R[0, ja] == -pushers
    # the observation reads does() and the next state
    assert flat.O[0, 1].tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # all push, box 1: all 'true'
    assert flat.O[7, 1].tolist() == [1.0] + [0.0] * 7  # nobody pushes: all 'false'


def test_static_write_targets_are_required() -> None:
    loaded = load_text(GATHER.replace("seen[self] := pos[held[self]];", "pos[held[self]] := l1;"))
    messages = [d.message for d in run_checks(loaded)]
    assert any("known statically" in msg for msg in messages)
