"""The ``.dpomdp`` reader, writer and importer (macdec_dsl.dpomdp).

Hand-written fixtures (tests/fixtures/dpomdp) pin the format's semantics with exact values;
the MADP benchmark files (shared folder, ``@pytest.mark.benchmarks``) are checked against the
sizes table of their SOURCES.md, the optimal values of NOTES.md (horizon 2, brute force) and
the known Dec-Tiger numbers, and all of them must survive a write/read round trip unchanged.
"""

from __future__ import annotations

import gzip
import hashlib
import itertools
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from macdec_dsl.dpomdp import (
    FlatModel,
    dpomdp_to_model,
    flat_to_model,
    load_dpomdp_text,
    read_dpomdp,
    write_dpomdp,
)
from macdec_dsl.dpomdp.flat import component_table, components, joint_index
from macdec_dsl.dpomdp.to_model import identifier, joint_action_ir
from macdec_dsl.errors import MacdecError
from macdec_dsl.model import CompiledModel

FIXTURES = Path(__file__).parent / "fixtures" / "dpomdp"
BIG = "fireFighting_2_4_3.dpomdp.gz"


def fixture(name: str) -> FlatModel:
    return read_dpomdp(FIXTURES / name, file=name)


def error_of(source: str | Path, file: str = "f.dpomdp") -> MacdecError:
    with pytest.raises(MacdecError) as info:
        read_dpomdp(source, file=file)
    return info.value


def first_line(exc: MacdecError) -> str:
    return exc.render().splitlines()[0]


# -- flat model ------------------------------------------------------------------------------------
def test_joint_indices_last_agent_fastest() -> None:
    sizes = (3, 2, 4)
    table = component_table(sizes)
    assert table.shape == (24, 3)
    for j, row in enumerate(table.tolist()):
        assert joint_index(row, sizes) == j
        assert components(j, sizes) == tuple(row)
    assert joint_index((1, 0, 2), sizes) == 1 * 8 + 0 * 4 + 2
    assert table[1].tolist() == [0, 0, 1]  # the last agent moves first
    with pytest.raises(ValueError):
        joint_index((0, 2, 0), sizes)


def test_flat_model_helpers_and_read_only() -> None:
    m = fixture("wildcards.dpomdp")
    assert m.n_actions == (2, 2) and m.n_joint_actions == 4 and m.n_joint_observations == 4
    assert m.joint_action((1, 0)) == 2 and m.action_components(3) == (1, 1)
    assert m.joint_observation((1, 1)) == 3 and m.observation_components(2) == (1, 0)
    assert m.joint_action_label(2) == "go a0"
    assert m.joint_observation_label(1) == "dark o1"
    with pytest.raises(ValueError):
        m.T[0, 0, 0] = 0.5
    with pytest.raises(ValueError, match="shape"):
        FlatModel(m.agents, m.states, m.actions, m.observations, 1.0, m.b0[:2], m.T, m.O, m.R)


# -- format semantics: exact values from the hand-written fixtures ------------------------------------
def test_wildcards_rows_matrices_overrides_and_cost() -> None:
    m = fixture("wildcards.dpomdp")
    assert m.agents == ("agent1", "agent2")
    assert m.states == ("left", "mid", "right")
    assert m.actions == (("stay", "go"), ("a0", "a1"))  # agent 2 declared by count
    assert m.observations == (("dark", "light"), ("o0", "o1"))
    assert m.discount == 0.5 and m.values == "cost" and m.start_kind == "vector"
    assert m.b0.tolist() == [0.25, 0.25, 0.5]
    third = 1.0 / 3.0
    expected_t = {
        0: [[1, 0, 0], [0, 1, 0], [0, 0, 1]],  # identity
        1: [[0, 0, 1], [0, 0, 1], [0, 0, 1]],  # '* : right : 1' then zeros override identity
        2: [[0, 0.5, 0.5], [0, 1, 0], [0, 0, 1]],  # 'go *' row for left only
        3: [[third] * 3, [0.25, 0, 0.75], [third] * 3],  # uniform over the row, then joint index 3
    }
    for ja, rows in expected_t.items():
        assert m.T[:, ja, :].tolist() == rows, ja
    q = [0.25] * 4
    expected_o = {
        0: [q, q, [0.4, 0.1, 0.4, 0.1]],  # '* 0' row form
        1: [q, [0, 0, 0.5, 0.5], q],  # 'light *' / 'dark *' component wildcards
        2: [q, q, [0.4, 0.1, 0.4, 0.1]],
        3: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0.5, 0.5]],  # matrix form
    }
    for ja, rows in expected_o.items():
        assert m.O[ja].tolist() == rows, ja
    # values: cost -> every reward negated
    assert m.R.tolist() == [[-1, -1, -1, -4], [-1, -1, -8, -1], [-2.5, -2.5, -1, -1]]


def test_reward_entries_set_or_accumulate_expectations() -> None:
    m = fixture("reward_accumulate.dpomdp")
    assert m.start_kind == "state" and m.b0.tolist() == [0.0, 1.0]
    # joint actions: xx xy yx yy; see the fixture's comments for each number
    assert m.R.tolist() == [
        [1 + 4 + 4, 1 + 2, 1 + 1.5, 1 + 2 + 2],
        [1 + 7, 1 + 7.5 + 2, 1, -3 + 0 + 2],
    ]


def test_cost_is_reward_negated() -> None:
    text = (FIXTURES / "reward_accumulate.dpomdp").read_text()
    reward = read_dpomdp(text)
    cost = read_dpomdp(text.replace("values: reward", "values: cost"))
    assert np.array_equal(cost.R, -reward.R)
    assert np.array_equal(cost.T, reward.T) and np.array_equal(cost.O, reward.O)


@pytest.mark.parametrize(
    ("start", "kind", "b0"),
    [
        ("start:\nuniform", "uniform", [0.5, 0.5]),
        ("start:\n0.75 0.25", "vector", [0.75, 0.25]),
        ("start: s-two", "state", [0.0, 1.0]),
        ("start: 0", "state", [1.0, 0.0]),
        ("start include: s-two", "include", [0.0, 1.0]),
        ("start include: 1 s-one", "include", [0.5, 0.5]),
        ("start exclude: s-one", "exclude", [0.0, 1.0]),
    ],
)
def test_start_forms(start: str, kind: str, b0: list[float]) -> None:
    text = (FIXTURES / "tiny.dpomdp").read_text().replace("start:\nuniform", start)
    m = read_dpomdp(text)
    assert m.start_kind == kind
    assert m.b0.tolist() == b0


def test_later_entries_overwrite_earlier_ones() -> None:
    text = (FIXTURES / "tiny.dpomdp").read_text()
    text = text.replace(
        "T: * :\nidentity\n",
        "T: * :\nidentity\nT: act * : s-one :\n0.5 0.5\nT: act wait : s-one :\nuniform\nT: act wait : s-one : s-two : 1\nT: act wait : s-one : s-one : 0\n",
    )
    m = read_dpomdp(text)
    assert m.T[0, 2].tolist() == [0.0, 1.0]  # act wait: the last two single entries win
    assert m.T[0, 3].tolist() == [0.5, 0.5]  # act act: the row form
    assert m.T[1, 3].tolist() == [0.0, 1.0]  # untouched identity row


def test_single_agent_joint_index_and_comments() -> None:
    text = (
        "# one agent\nagents: 1\ndiscount: 0.9\nvalues: reward\nstates: 2\nstart:\nuniform\n"
        "actions:\nx y\nobservations:\n3\n\nT: * :\nidentity\nT: y : 0 :   # comment after an entry\n0 1\n"
        "O: * :\nuniform\nR: 1 : * : * : * : 3\n"
    )
    m = read_dpomdp(text)
    assert m.T[0, 1].tolist() == [0.0, 1.0] and m.T[0, 0].tolist() == [1.0, 0.0]
    assert m.O[0, 0].tolist() == [1 / 3] * 3
    assert m.R.tolist() == [[0.0, 3.0], [0.0, 3.0]]


def test_sources_path_text_bytes_and_gzip(tmp_path: Path) -> None:
    path = FIXTURES / "wildcards.dpomdp"
    by_path = read_dpomdp(path)
    data = path.read_bytes()
    packed = tmp_path / "wildcards.dpomdp.gz"
    packed.write_bytes(gzip.compress(data))
    assert by_path.same_as(read_dpomdp(str(path)))
    assert by_path.same_as(read_dpomdp(data.decode()))
    assert by_path.same_as(read_dpomdp(data))
    assert by_path.same_as(read_dpomdp(packed))
    assert load_dpomdp_text(packed) == (data.decode(), str(packed))


# -- errors ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "header"),
    [
        ("bad_state_name.dpomdp", "15:20: error: unknown state 'tiger-middle'"),
        (
            "bad_row_sum.dpomdp",
            "15:1: error: transition probabilities T(· | s=s1, ja=a1 a0) sum to 0.9, not 1 (last set by this entry)",
        ),
        ("bad_header_order.dpomdp", "2:1: error: expected 'discount:', found 'states'"),
        (
            "bad_matrix_row.dpomdp",
            "15:7: error: too many numbers in row 2 of the transition matrix: expected 2, found 3",
        ),
        ("bad_probability.dpomdp", "15:18: error: probability 1.5 is outside [0, 1]"),
        ("bad_joint_action.dpomdp", "17:4: error: a joint action has one action per agent (2), found 3"),
    ],
)
def test_malformed_fixtures_report_line_and_column(name: str, header: str) -> None:
    exc = error_of(FIXTURES / name, file=name)
    assert first_line(exc) == f"{name}:{header}"
    assert len(exc.diagnostics) == 1 and exc.diagnostics[0].span is not None


def test_error_renders_source_line_and_caret() -> None:
    exc = error_of(FIXTURES / "bad_state_name.dpomdp", file="bad.dpomdp")
    assert exc.render() == (
        "bad.dpomdp:15:20: error: unknown state 'tiger-middle'\n"
        " 15 | T: listen listen : tiger-middle : tiger-left : 1.0\n"
        "    |                    ^^^^^^^^^^^^\n"
        "  = hint: did you mean 'tiger-left'?"
    )
    span = exc.diagnostics[0].span
    assert span is not None
    text = (FIXTURES / "bad_state_name.dpomdp").read_text()
    assert text[span.start : span.end] == "tiger-middle"


TINY = (FIXTURES / "tiny.dpomdp").read_text()


@pytest.mark.parametrize(
    ("old", "new", "header"),
    [
        ("R: act act", "R: act jump", "18:8: error: unknown action 'jump' of agent 2"),
        (
            "R: act act : s-one",
            "R: 4 : s-one",
            "18:4: error: joint action index 4 is out of range: there are 4 (0..3)",
        ),
        (
            "start:\nuniform",
            "start: 2",
            "6:8: error: state index 2 is out of range: there are 2 states (0..1)",
        ),
        ("start:\nuniform", "start:\n0.5 0.6", "7:1: error: the start distribution sums to 1.1, not 1"),
        ("T: * :\nidentity", "T: * : 0 : 1 0.5", "14:17: error: expected ':' at the end of this T: entry"),
        ("* : * : 10", "* : * : 10 : 3", "18:33: error: too many ':' in the R: entry"),
        ("discount: 1", "discount: 1.5", "3:11: error: the discount must lie in [0, 1], found 1.5"),
        ("states: s-one s-two", "states: s-one 2x", "5:15: error: '2x' is not a valid state name"),
        (
            "O: * :\nuniform",
            "O: * :\nidentity",
            "17:1: error: 'identity' is not allowed here: expected a 2 x 4 matrix or 'uniform'",
        ),
        (
            "O: * :\nuniform",
            "O: * : * :\n0.5 0.5 0.5",
            "17:12: error: too few numbers in the observation row: expected 4, found 3",
        ),
        (
            "O: * :\nuniform\n",
            "",
            "error: observation probabilities O(· | ja=wait wait, s'=s-one) are never specified (they sum to 0)",
        ),
    ],
)
def test_inline_errors(old: str, new: str, header: str) -> None:
    assert old in TINY
    exc = error_of(TINY.replace(old, new, 1))
    # a row that no entry ever set has no entry to blame: no span, no position
    assert first_line(exc) == (header if header.startswith("error:") else f"f.dpomdp:{header}")


def test_unknown_name_hint_lists_choices() -> None:
    exc = error_of(TINY.replace("R: act act", "R: act jump"))
    assert exc.diagnostics[0].hint == "known: wait, act"


# -- writer ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["wildcards.dpomdp", "reward_accumulate.dpomdp", "tiny.dpomdp"])
def test_write_read_round_trip_fixtures(name: str) -> None:
    m = fixture(name)
    text = write_dpomdp(m)
    again = read_dpomdp(text)
    assert again.same_as(m)
    assert write_dpomdp(again) == text  # a fixed point


def test_writer_counts_for_default_names_and_sanitizes() -> None:
    m = fixture("wildcards.dpomdp")
    text = write_dpomdp(m)
    lines = text.splitlines()
    assert "agents: 2" in lines  # default agent names -> a count
    i = lines.index("actions:")
    assert lines[i + 1 : i + 3] == ["stay go", "2"]
    odd = FlatModel(
        agents=("robot one", "robot-2"),
        states=("at door", "9lives"),
        actions=m.actions,
        observations=m.observations,
        discount=1.0,
        b0=[1.0, 0.0],
        T=np.broadcast_to(np.eye(2)[:, None, :], (2, 4, 2)),
        O=np.full((4, 2, 4), 0.25),
        R=np.zeros((2, 4)),
    )
    back = read_dpomdp(write_dpomdp(odd))
    assert back.agents == ("robot_one", "robot-2")
    assert back.states == ("at_door", "x9lives")
    assert np.array_equal(back.T, odd.T)


# -- compiled model ----------------------------------------------------------------------------------
def eval_ir(node: Any, actions: tuple[int, ...], state: int, nxt: int) -> float:
    """A tiny reference evaluator for the value IR the importer emits."""
    op = node[0]
    if op == "c":
        return node[1]
    if op == "aidx":
        return actions[node[1]]
    if op == "s":
        return state
    if op == "n":
        return nxt
    if op in ("+", "*"):
        x, y = (eval_ir(a, actions, state, nxt) for a in node[1:])
        return x + y if op == "+" else x * y
    raise AssertionError(op)


def test_flat_to_model_structure() -> None:
    text = (FIXTURES / "wildcards.dpomdp").read_text()
    flat = read_dpomdp(text)
    model = flat_to_model(flat, "wildcards", text, horizon=3)
    assert isinstance(model, CompiledModel)
    assert model.horizon == 3 and model.discount == 0.5 and model.source == "wildcards.dpomdp"
    assert len(model.source_hash) == 64
    assert [v.name for v in model.variables] == ["state"]
    assert model.variables[0].values == ["left", "mid", "right"] and model.variables[0].kind == "enum"
    assert [a.name for a in model.agents] == ["agent1", "agent2"]
    for agent, acts, obs in zip(model.agents, flat.actions, flat.observations, strict=True):
        assert agent.actions == list(acts)
        assert [(v.name, v.values) for v in agent.observations] == [("obs", list(obs))]
        assert [o.name for o in agent.options] == list(acts)
        for a, opt in enumerate(agent.options):
            assert opt.primitive and opt.init == [True] * len(obs) and opt.action == [a] * len(obs)
            assert opt.stop == [1.0] * len(obs) and opt.terminal == list(range(len(obs)))
    ja_ir = joint_action_ir(flat.n_actions)
    for ja, comps in enumerate(component_table(flat.n_actions).tolist()):
        assert eval_ir(ja_ir, tuple(comps), 0, 0) == ja
    (rule,) = model.rules
    (effect,) = rule.effects
    (clause,) = effect.clauses
    assert clause.guard is None
    (branch,) = clause.branches
    assert branch.writes[0].var == 0 and branch.writes[0].value == ["dtab", "T", [["s", 0], ja_ir]]
    (obs_fn,) = model.observations
    assert obs_fn.members == [(0, 0), (1, 0)] and obs_fn.initial == ["c", 0]
    assert [c.value for c in obs_fn.cases] == [["dtab", "O", [ja_ir, ["n", 0]]]]
    assert [r.value for r in model.rewards] == [["tab", "R", [["s", 0], ja_ir]]]
    assert model.init[0].vars == [0]
    assert [tuple(row) for row in model.init[0].table] == [([0], 0.25), ([1], 0.25), ([2], 0.5)]
    for key in ("T", "O", "R", "b0"):
        assert np.array_equal(np.array(model.tables[key]), getattr(flat, key))
    assert CompiledModel.model_validate(model.model_dump(mode="json")).content_hash() == model.content_hash()


def test_dpomdp_to_model_from_a_file_and_array_tables() -> None:
    path = FIXTURES / "reward_accumulate.dpomdp"
    model = dpomdp_to_model(path, horizon=4)
    assert model.name == "reward_accumulate" and model.source == str(path) and model.horizon == 4
    assert model.source_hash == hashlib.sha256(path.read_bytes()).hexdigest()
    assert [o.name for o in model.agents[0].options] == ["x", "y"]
    # tables as numpy arrays (no copy) give the same model to the engine
    from macdec_dsl.flat import flat_tensors

    flat = read_dpomdp(path)
    arrays = flat_to_model(flat, "r", "", as_lists=False)
    assert arrays.tables["T"] is flat.T
    lists, direct = flat_tensors(model), flat_tensors(arrays)
    for key in ("T", "O", "R", "b0"):
        assert np.array_equal(getattr(lists, key), getattr(direct, key))
        assert np.allclose(getattr(direct, key), getattr(flat, key), rtol=0, atol=1e-12)


def test_identifiers_are_sanitized_and_unique() -> None:
    taken: set[str] = set()
    assert [identifier(n, taken) for n in ["open-left", "open_left", "3way", "a b"]] == [
        "open_left",
        "open_left_2",
        "_3way",
        "a_b",
    ]


# -- the MADP benchmark files --------------------------------------------------------------------------
def markdown_table(text: str, heading: str) -> list[list[str]]:
    """Body rows (cells stripped, escaped pipes kept) of the first table under ``heading``."""
    section = text.split(heading, 1)[1]
    rows = []
    for line in section.splitlines()[1:]:
        if line.startswith("#"):
            break
        if not line.startswith("|"):
            if rows:
                break
            continue
        cells = [c.strip().replace("\0", "|") for c in line.replace("\\|", "\0").strip("|").split("|")]
        rows.append(cells)
    return rows[2:]  # drop the header and the |---| rule


def unquote(cell: str) -> str:
    return cell.strip("`")


@pytest.fixture(scope="session")
def dpomdp_dir(benchmarks_dir: Path) -> Path:
    return benchmarks_dir / "dpomdp"


@pytest.fixture(scope="session")
def bench_models(dpomdp_dir: Path) -> dict[str, FlatModel]:
    """Every benchmark file except example.dpomdp, read once (with its reading time)."""
    out: dict[str, FlatModel] = {}
    for path in sorted(dpomdp_dir.glob("*.dpomdp*")):
        if path.name != "example.dpomdp":
            out[path.name] = read_dpomdp(path)
    return out


@pytest.mark.benchmarks
def test_benchmark_sizes_match_sources_table(dpomdp_dir: Path, bench_models: dict[str, FlatModel]) -> None:
    rows = markdown_table((dpomdp_dir / "SOURCES.md").read_text(), "## Problem sizes")
    names = {unquote(r[0]) for r in rows}
    assert names - {"example.dpomdp"} == set(bench_models), "SOURCES.md and the folder disagree"
    checked = 0
    for cells in rows:
        name, discount, n_s, n_a, n_o, n_ja, n_jo = (unquote(c) for c in cells[:2] + cells[3:])
        start = cells[2].lstrip("`")  # e.g. "`uniform`", "vector `0.8 0.2`", "`start: S11` (...)"
        if name == "example.dpomdp":
            continue
        m = bench_models[name]
        assert m.n_states == int(n_s), name
        assert m.n_actions == tuple(int(x) for x in n_a.split(",")), name
        assert m.n_observations == tuple(int(x) for x in n_o.split(",")), name
        assert (m.n_joint_actions, m.n_joint_observations) == (int(n_ja), int(n_jo)), name
        assert m.discount == float(discount), name
        support = np.flatnonzero(m.b0)
        if start == "uniform`":
            assert m.start_kind == "uniform" and np.allclose(m.b0, 1 / m.n_states), name
        elif start.startswith("vector"):
            assert m.start_kind == "vector", name
            point = re.search(r"point mass on state (\d+)", start)
            listed = re.search(r"vector `([\d. ]+)`", start)
            if point:
                assert support.tolist() == [int(point.group(1))] and m.b0[support[0]] == 1.0, name
            else:
                assert listed, start
                assert m.b0.tolist() == [float(x) for x in listed.group(1).split()], name
        elif start.startswith("start: "):  # a single named state
            state = start.split("`")[0].split(":")[1].strip()
            assert m.start_kind == "state" and support.tolist() == [m.states.index(state)], name
        elif start.startswith("start include:"):
            assert m.start_kind == "include", name
            count = re.search(r"(\d+) named states", start)
            if count:
                assert len(support) == int(count.group(1)), name
            else:
                listed_states = start.split("`")[0].split(":")[1].split()
                assert sorted(m.states[i] for i in support) == sorted(listed_states), name
            assert np.allclose(m.b0[support], 1 / len(support)), name
        else:
            raise AssertionError(f"unexpected start cell {start!r}")
        assert np.allclose(m.T.sum(axis=2), 1.0) and np.allclose(m.O.sum(axis=2), 1.0), name
        checked += 1
    assert checked == len(bench_models)


@pytest.mark.benchmarks
def test_dectiger_tensors(bench_models: dict[str, FlatModel]) -> None:
    m = bench_models["dectiger.dpomdp"]
    assert m.states == ("tiger-left", "tiger-right")
    assert m.actions == (("listen", "open-left", "open-right"),) * 2
    assert m.observations == (("hear-left", "hear-right"),) * 2
    assert m.b0.tolist() == [0.5, 0.5]
    listen = m.joint_action((0, 0))
    for ja in range(9):
        expected = [[1.0, 0.0], [0.0, 1.0]] if ja == listen else [[0.5, 0.5], [0.5, 0.5]]
        assert m.T[:, ja, :].tolist() == expected, ja
        if ja != listen:
            assert m.O[ja].tolist() == [[0.25] * 4] * 2, ja
    # jo: hear-left hear-left, hear-left hear-right, hear-right hear-left, hear-right hear-right
    assert m.O[listen].tolist() == [[0.7225, 0.1275, 0.1275, 0.0225], [0.0225, 0.1275, 0.1275, 0.7225]]
    L, OL, OR = 0, 1, 2
    expected_r = {
        (L, L): (-2, -2),
        (OL, OL): (-50, 20),
        (OR, OR): (20, -50),
        (OL, OR): (-100, -100),
        (OR, OL): (-100, -100),
        (OL, L): (-101, 9),
        (L, OL): (-101, 9),
        (OR, L): (9, -101),
        (L, OR): (9, -101),
    }
    for (a1, a2), (left, right) in expected_r.items():
        ja = m.joint_action((a1, a2))
        assert m.R[:, ja].tolist() == [left, right], (a1, a2)


def horizon2_value(m: FlatModel, gamma: float) -> float:
    """Optimal horizon-2 value by brute force over agent 1's observation->action maps
    (agent 2 best-responds per observation); two agents only."""
    (A1, A2), (O1, O2) = m.n_actions, m.n_observations
    maps = np.array(list(itertools.product(range(A1), repeat=O1)))  # (N, O1)
    best = -np.inf
    for ja0 in range(m.n_joint_actions):
        joint = np.einsum("s,st,to->to", m.b0, m.T[:, ja0, :], m.O[ja0])  # P(s', jo)
        q = (joint.T @ m.R).reshape(O1, O2, A1, A2)  # expected R at t=1 per (jo, ja1)
        g = q[np.arange(O1)[None, :], :, maps, :]  # (N, O1, O2, A2)
        later = g.sum(axis=1).max(axis=2).sum(axis=1).max()
        best = max(best, float(m.b0 @ m.R[:, ja0]) + gamma * later)
    return best


@pytest.mark.benchmarks
def test_horizon2_values_match_notes(dpomdp_dir: Path, bench_models: dict[str, FlatModel]) -> None:
    rows = markdown_table((dpomdp_dir / "NOTES.md").read_text(), "## Optimal values")
    checked = []
    for cells in rows:
        name, gamma_cell, h2 = cells[0] + ".dpomdp", cells[1], cells[2]
        m = bench_models[name]
        if len(m.actions[0]) ** len(m.observations[0]) > 5000:  # Mars, Grid3x3corners: too many maps
            continue
        gamma = m.discount if "(file)" in gamma_cell else float(gamma_cell)
        assert horizon2_value(m, gamma) == pytest.approx(float(h2), abs=1e-4), (name, gamma)
        checked.append(name)
    assert {"GridSmall.dpomdp", "fireFighting_2_3_3.dpomdp", "dectiger.dpomdp"} <= set(checked)


@pytest.mark.benchmarks
def test_example_dpomdp_is_rejected(dpomdp_dir: Path) -> None:
    exc = error_of(dpomdp_dir / "example.dpomdp", file="example.dpomdp")
    assert (
        first_line(exc)
        == "example.dpomdp:199:6: error: action index 2 is out of range: agent 2 has 2 actions (0..1)"
    )
    assert " 199 | T: 1 2 :" in exc.render()


@pytest.mark.benchmarks
def test_benchmark_round_trip(bench_models: dict[str, FlatModel]) -> None:
    for name, m in bench_models.items():
        if name == BIG:
            continue
        again = read_dpomdp(write_dpomdp(m), file=name)
        assert again.same_as(m), name


@pytest.mark.benchmarks
@pytest.mark.slow
def test_big_benchmark_round_trip(bench_models: dict[str, FlatModel]) -> None:
    m = bench_models[BIG]
    again = read_dpomdp(write_dpomdp(m))
    assert again.same_as(m)


@pytest.mark.benchmarks
def test_big_benchmark_reads_fast(dpomdp_dir: Path) -> None:
    t0 = time.perf_counter()
    m = read_dpomdp(dpomdp_dir / BIG)
    assert m.n_states == 2025
    assert time.perf_counter() - t0 < 15.0  # about 1-3 s here


@pytest.mark.benchmarks
def test_benchmark_observations_factorise(bench_models: dict[str, FlatModel]) -> None:
    """Every MADP file's O is a product of per-agent marginals (a fact the planners may use)."""
    for name, m in bench_models.items():
        assert m.observation_factorisation_error() < 1e-12, name


@pytest.mark.benchmarks
def test_compiled_model_reproduces_the_tensors(bench_models: dict[str, FlatModel]) -> None:
    """flat_to_model -> the engine's exact expansion gives back T, O, R and b0."""
    from macdec_dsl.flat import flat_tensors
    from macdec_dsl.validate import validate_model

    for name in (
        "dectiger.dpomdp",
        "broadcastChannel.dpomdp",
        "GridSmall.dpomdp",
        "relay4.dpomdp",
        "fireFighting_2_3_3.dpomdp",
    ):
        m = bench_models[name]
        model = flat_to_model(m, name.split(".")[0], "", horizon=2)
        validate_model(model, name)
        tensors = flat_tensors(model)
        for key in ("T", "O", "R", "b0"):
            assert np.allclose(getattr(tensors, key), getattr(m, key), rtol=0, atol=1e-12), (name, key)
