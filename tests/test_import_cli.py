"""``macdec import`` (.dpomdp -> readable .mdp text), ``macdec export`` (model -> .dpomdp) and
``macdec compile`` of .dpomdp files.

The central property: importing a Dec-POMDP as language text and compiling that text gives the
file's tensors back (T, O, R, b0 equal to 1e-12), for hand-made models and for every shared
benchmark file small enough (|S| x |joint A| <= 5000); exporting and reading back gives them
exactly.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from macdec_dsl import pipeline
from macdec_dsl.cli import app
from macdec_dsl.dpomdp import FlatModel, read_dpomdp, write_dpomdp
from macdec_dsl.dpomdp.to_mdp import compare_to_flat, flat_to_mdp
from macdec_dsl.errors import MacdecError
from macdec_dsl.flat import flat_tensors

runner = CliRunner()

# Every shared benchmark file with |S| x |joint A| <= 5000 (test_the_round_trip_list_is_complete
# checks this list against the folder). The slow ones take from a few seconds to minutes to
# compile: the engine expands one stochastic clause at a time.
ROUND_TRIP = [
    "2generals.dpomdp",
    "GridSmall.dpomdp",
    "broadcastChannel.dpomdp",
    "dectiger.dpomdp",
    "dectiger_skewed.dpomdp",
    "prisoners.dpomdp",
    "recycling.dpomdp",
    "relay4.dpomdp",
    pytest.param("oneDoor_2_7_0.20_0.00_0_2.dpomdp", marks=pytest.mark.slow),
    pytest.param("fireFighting_2_3_3.dpomdp", marks=pytest.mark.slow),
    pytest.param("boxPushingUAI07.dpomdp", marks=pytest.mark.slow),
    pytest.param("Grid3x3corners.dpomdp", marks=pytest.mark.slow),
]
ROUND_TRIP_LIMIT = 5000


def invoke(*args: str | Path, env: dict[str, str] | None = None) -> Result:
    return runner.invoke(app, [str(a) for a in args], env=env)


def names(params: list) -> list[str]:  # type: ignore[type-arg]
    return [p if isinstance(p, str) else p.values[0] for p in params]


def assert_same_tensors(compiled: object, flat: FlatModel, atol: float = 1e-12) -> None:
    for key in ("T", "O", "R", "b0"):
        got, want = getattr(compiled, key), getattr(flat, key)
        assert got.shape == want.shape, key
        assert np.allclose(got, want, rtol=0.0, atol=atol), (key, float(np.max(np.abs(got - want))))


def random_flat(
    actions: tuple[tuple[str, ...], ...],
    states: tuple[str, ...] = ("s0", "s1", "s2"),
    observations: tuple[tuple[str, ...], ...] | None = None,
    seed: int = 0,
    discount: float = 0.9,
    sparse: bool = True,
) -> FlatModel:
    """A random Dec-POMDP whose O factorises over the agents (what the language can express)."""
    rng = np.random.default_rng(seed)
    n = len(actions)
    obs = observations or tuple(("hi", "lo") for _ in range(n))
    S, JA = len(states), math.prod(len(a) for a in actions)
    T = rng.random((S, JA, S)) * (rng.random((S, JA, S)) < (0.6 if sparse else 2.0))
    T[..., 0] += 0.05
    T /= T.sum(axis=2, keepdims=True)
    O = np.ones((JA, S, 1))
    for o in obs:
        m = rng.random((JA, S, len(o))) + 0.1
        m /= m.sum(axis=2, keepdims=True)
        O = (O[..., :, None] * m[..., None, :]).reshape(JA, S, -1)
    R = np.round(rng.normal(size=(S, JA)) * 10, 2)
    b0 = np.full(S, 1.0 / S)
    return FlatModel(
        agents=tuple(f"agent{i + 1}" for i in range(n)),
        states=states,
        actions=actions,
        observations=obs,
        discount=discount,
        b0=b0,
        T=T,
        O=O,
        R=R,
    )


def write_flat(flat: FlatModel, path: Path) -> Path:
    path.write_text(write_dpomdp(flat), encoding="utf-8")
    return path


def compile_text(path: Path):  # type: ignore[no-untyped-def]
    return flat_tensors(pipeline.compile_path(path))


# ---- import: hand-made models (always run) -------------------------------------------------------


def test_import_tiny_fixture(repo_root: Path, tmp_path: Path) -> None:
    source = repo_root / "tests" / "fixtures" / "dpomdp" / "tiny.dpomdp"
    out = tmp_path / "tiny.mdp"
    result = invoke("import", source, "-o", out, "--horizon", "3")
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.stdout and "same tensors" in result.stdout
    text = out.read_text()
    assert text.startswith("// tiny: imported by `macdec import` from ")
    assert str(source) in text.splitlines()[0]
    assert "Hand-written fixture (macdec tests)" in text  # the file's own header comment is quoted
    for line in (
        "domain tiny;",
        "horizon 3;",
        "type State = {s_one, s_two};",
        "state s : State;",
        "init s ~ uniform;",
        "action wait;",
        "action act;",
        "observe o_agent1 : Obs for agent1 {",
        "reward r: match (agent1, agent2) {",
    ):
        assert line in text, line
    assert "rule dynamics" not in text  # T is the identity: nothing ever changes
    assert "s-one -> s_one" in text  # renamed names are listed
    assert_same_tensors(compile_text(out), read_dpomdp(source))


def test_import_writes_one_clause_per_distinct_row(tmp_path: Path) -> None:
    flat = random_flat((("stay", "go"), ("stay", "go")), sparse=False)  # 3 x 4 different rows
    out = tmp_path / "m.mdp"
    assert invoke("import", write_flat(flat, tmp_path / "m.dpomdp"), "-o", out).exit_code == 0
    text = out.read_text()
    rule = [
        line.strip() for line in text.split("rule dynamics {", 1)[1].split("\n}", 1)[0].strip().splitlines()
    ]
    assert len(rule) == 3 * 4
    assert rule[0].startswith("when s == s0 and does(agent1, stay) and does(agent2, stay) -> s := {s0: ")
    assert rule[1].startswith("else when s == s0 and does(agent1, stay) and does(agent2, go) -> s := {s0: ")
    assert rule[-1].startswith("else -> s := {s0: ")
    assert_same_tensors(compile_text(out), flat)


def test_identical_rows_share_a_clause(tmp_path: Path) -> None:
    # a reset problem: every joint action but (a, a) puts the state back to s0
    acts = (("a", "b"), ("a", "b"))
    flat0 = random_flat(acts, seed=3)
    T = np.zeros_like(flat0.T)
    T[:, 1:, 0] = 1.0
    T[:, 0, :] = [0.2, 0.3, 0.5]
    flat = FlatModel(flat0.agents, flat0.states, acts, flat0.observations, 1.0, flat0.b0, T, flat0.O, flat0.R)
    text = flat_to_mdp(flat, "reset")
    rule = [
        line.strip() for line in text.split("rule dynamics {", 1)[1].split("\n}", 1)[0].strip().splitlines()
    ]
    assert rule == [
        "when does(agent1, a) and does(agent2, a) -> s := {s0: 0.2, s1: 0.3, s2: 0.5};",
        "else -> s := s0;",
    ]
    assert compare_to_flat(text, flat) <= 1e-12


def test_agents_with_different_actions(tmp_path: Path) -> None:
    flat = random_flat((("wait", "act"), ("wait", "jump", "act")), seed=1)
    out = tmp_path / "m.mdp"
    assert invoke("import", write_flat(flat, tmp_path / "m.dpomdp"), "-o", out).exit_code == 0
    text = out.read_text()
    assert "action wait;" in text and "action act;" in text
    assert "action jump for agent2;" in text
    assert text.index("action wait;") < text.index("action jump for agent2;") < text.index("action act;")
    assert_same_tensors(compile_text(out), flat)


@pytest.mark.parametrize(
    "actions",
    [(("a", "b", "c"),), (("a", "b"), ("a", "b", "c"), ("x", "a"))],
    ids=["one agent", "three agents"],
)
def test_any_number_of_agents(actions: tuple[tuple[str, ...], ...]) -> None:
    flat = random_flat(actions, seed=9)
    text = flat_to_mdp(flat, "m")
    assert f"reward r: match ({', '.join(flat.agents)}) {{" in text
    if len(actions) == 3:
        assert "action x for agent3;" in text  # the file's names keep their spelling
    assert compare_to_flat(text, flat) <= 1e-12


def test_agents_whose_action_orders_disagree(tmp_path: Path) -> None:
    flat = random_flat((("left", "right"), ("right", "left")), seed=2)
    out = tmp_path / "m.mdp"
    assert invoke("import", write_flat(flat, tmp_path / "m.dpomdp"), "-o", out).exit_code == 0
    text = out.read_text()
    assert "action agent1_left for agent1;" in text and "action agent2_right for agent2;" in text
    assert_same_tensors(compile_text(out), flat)


def test_agents_with_different_observations(tmp_path: Path) -> None:
    flat = random_flat((("a", "b"), ("a", "b")), observations=(("beep", "hum"), ("beep", "buzz", "hum")))
    out = tmp_path / "m.mdp"
    assert invoke("import", write_flat(flat, tmp_path / "m.dpomdp"), "-o", out).exit_code == 0
    text = out.read_text()
    assert "type Obs_agent1 = {beep, hum};" in text
    assert "type Obs_agent2 = {beep_2, buzz, hum_2};" in text  # enum values are global names
    assert_same_tensors(compile_text(out), flat)


def test_names_that_clash_with_the_language(tmp_path: Path) -> None:
    flat = random_flat(
        (("does", "min"), ("does", "min")),
        states=("state", "init", "agent1", "s", "3x", "State", "listen-left", "listen_left"),
        observations=(("true", "else"), ("true", "else")),
        seed=4,
    )
    out = tmp_path / "m.mdp"
    result = invoke("import", write_flat(flat, tmp_path / "m.dpomdp"), "-o", out)
    assert result.exit_code == 0, result.output
    assert_same_tensors(compile_text(out), flat)


def test_large_sets_of_states_become_named_sets(tmp_path: Path) -> None:
    S = 12
    acts = (("a", "b"), ("a", "b"))
    base = random_flat(acts, states=tuple(f"s{k}" for k in range(S)), seed=5)
    R = np.zeros((S, 4))
    R[: S // 2, 0] = 1.0  # reward 1 in the first half of the states under (a, a)
    flat = FlatModel(base.agents, base.states, acts, base.observations, 0.9, base.b0, base.T, base.O, R)
    text = flat_to_mdp(flat, "sets")
    assert "set Group1 : State = {s0, s1, s2, s3, s4, s5};" in text
    assert "exists(x in Group1: s == x)" in text
    assert compare_to_flat(text, flat) <= 1e-12


def test_import_refuses_observations_that_do_not_factorise(tmp_path: Path) -> None:
    flat = random_flat((("a", "b"), ("a", "b")))
    O = np.zeros_like(flat.O)
    O[..., 0] = 0.5  # both hear "hi" ...
    O[..., 3] = 0.5  # ... or both hear "lo": perfectly correlated
    bad = FlatModel(
        flat.agents, flat.states, flat.actions, flat.observations, 0.9, flat.b0, flat.T, O, flat.R
    )
    out = tmp_path / "never.mdp"
    result = invoke("import", write_flat(bad, tmp_path / "bad.dpomdp"), "-o", out)
    assert result.exit_code == 1
    assert "not the product of the agents' marginals" in result.stderr
    assert "Traceback" not in result.output and not out.exists()
    with pytest.raises(MacdecError, match="independently"):
        flat_to_mdp(bad, "bad")


def test_import_errors(repo_root: Path, tmp_path: Path, domains_dir: Path) -> None:
    out = tmp_path / "never.mdp"
    broken = repo_root / "tests" / "fixtures" / "dpomdp" / "bad_row_sum.dpomdp"
    result = invoke("import", broken, "-o", out)
    assert result.exit_code == 1
    assert re.search(re.escape(str(broken)) + r":\d+:\d+: error", result.stderr)
    assert invoke("import", domains_dir / "dectiger.mdp", "-o", out).exit_code == 1
    assert invoke("import", tmp_path / "missing.dpomdp", "-o", out).exit_code == 1
    assert invoke("import", broken, "--horizon", "0", "-o", out).exit_code == 2
    assert not out.exists()


def test_import_json_and_default_output(
    repo_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    source = repo_root / "tests" / "fixtures" / "dpomdp" / "tiny.dpomdp"
    result = invoke("import", source, "--json", "--name", "tiny_task")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["output"] == "build/tiny.mdp" and (tmp_path / "build" / "tiny.mdp").is_file()
    assert data["domain"] == "tiny_task" and data["states"] == 2 and data["verified"] is True
    assert data["max_difference"] <= 1e-12
    assert "domain tiny_task;" in (tmp_path / "build" / "tiny.mdp").read_text()
    quiet = invoke("import", source, "--no-verify", "-o", tmp_path / "t.mdp")
    assert quiet.exit_code == 0 and quiet.stderr == "" and "same tensors" not in quiet.stdout


def test_import_skips_a_slow_verification_unless_asked(
    repo_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from macdec_dsl.cli import dpomdp

    monkeypatch.setattr(dpomdp, "VERIFY_BUDGET", -1.0)
    source = repo_root / "tests" / "fixtures" / "dpomdp" / "tiny.dpomdp"
    auto = invoke("import", source, "-o", tmp_path / "a.mdp")
    assert auto.exit_code == 0 and "note: not verified" in auto.stderr
    forced = invoke("import", source, "--verify", "--json", "-o", tmp_path / "b.mdp")
    assert json.loads(forced.stdout)["verified"] is True


# ---- export (always run) -------------------------------------------------------------------------


def test_export_a_domain(domains_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiger.dpomdp"
    result = invoke("export", domains_dir / "dectiger.mdp", "-o", out)
    assert result.exit_code == 0, result.output
    assert f"wrote {out}" in result.stdout and result.stderr == ""
    flat = read_dpomdp(out)
    tensors = flat_tensors(pipeline.compile_path(domains_dir / "dectiger.mdp"))
    for key in ("T", "O", "R", "b0"):
        np.testing.assert_array_equal(getattr(flat, key), getattr(tensors, key))
    assert flat.agents == ("a1", "a2") and flat.states == ("left", "right")
    # and back: the exported file imports to the same tensors
    mdp = tmp_path / "tiger.mdp"
    assert invoke("import", out, "-o", mdp).exit_code == 0
    assert_same_tensors(compile_text(mdp), flat)


def test_export_notes_what_the_format_cannot_hold(domains_dir: Path, tmp_path: Path) -> None:
    result = invoke("export", domains_dir / "meeting_grid.mdp", "-o", tmp_path / "m.dpomdp", "--json")
    assert result.exit_code == 0, result.output
    assert "note: the options of" in result.stderr
    assert json.loads(result.stdout)["notes"]


def test_export_refuses_a_model_too_large_for_tensors(domains_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "never.dpomdp"
    result = invoke("export", domains_dir / "warehouse_nocomm.mdp", "-o", out)
    assert result.exit_code == 1, result.output
    assert "too large" in result.stderr and "Traceback" not in result.output
    assert not out.exists()


# ---- compile of .dpomdp files --------------------------------------------------------------------


def test_compile_a_dpomdp_file(repo_root: Path, tmp_path: Path) -> None:
    source = repo_root / "tests" / "fixtures" / "dpomdp" / "tiny.dpomdp"
    out = tmp_path / "tiny.model.json"
    result = invoke("compile", source, "--horizon", "4", "-o", out, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert (data["kind"], data["horizon"], data["states"]) == ("dpomdp", 4, 2)
    assert data["tables_file"] == str(tmp_path / "tiny.model.npz")
    assert pipeline.load_model_any(out).horizon == 4
    text = invoke("compile", source, "-o", out)
    assert text.exit_code == 0 and "dense tables" in text.stdout


def test_compile_refuses_a_compiled_model(repo_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "d.model.json"
    assert invoke("compile", repo_root / "domains" / "dectiger.mdp", "-o", out).exit_code == 0
    result = invoke("compile", out, "-o", tmp_path / "again.json")
    assert result.exit_code == 1 and "already a compiled model" in result.stderr


# ---- the shared benchmark files -------------------------------------------------------------------


def sizes_table(sources_md: str) -> dict[str, dict[str, str]]:
    """The "Problem sizes" table of SOURCES.md: file name -> column -> cell."""
    section = sources_md.split("## Problem sizes", 1)[1]
    rows = [line for line in section.splitlines() if line.startswith("|")]

    def cells_of(line: str) -> list[str]:  # cells hold escaped bars: | \|S\| |
        return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]

    header = cells_of(rows[0])
    table = {}
    for line in rows[2:]:
        cells = cells_of(line)
        row = dict(zip(header, cells, strict=True))
        table[row["file"].strip("`")] = row
    return table


def pair(cell: str) -> list[int]:
    return [int(x) for x in cell.split(",")]


@pytest.mark.benchmarks
def test_compile_json_matches_the_sources_table(benchmarks_dir: Path, tmp_path: Path) -> None:
    folder = benchmarks_dir / "dpomdp"
    table = sizes_table((folder / "SOURCES.md").read_text(encoding="utf-8"))
    files = sorted(p.name for p in folder.iterdir() if p.name.endswith((".dpomdp", ".dpomdp.gz")))
    assert set(table) == set(files)
    checked = 0
    for name in files:
        if name == "example.dpomdp":  # a syntax demo that MADP itself rejects
            continue
        row = table[name]
        result = invoke("compile", folder / name, "-o", tmp_path / f"{name}.model.json", "--json")
        assert result.exit_code == 0, (name, result.output)
        data = json.loads(result.stdout)
        assert data["states"] == int(row["|S|"]), name
        assert [a["actions"] for a in data["per_agent"]] == pair(row["|A_1|,|A_2|"]), name
        assert [a["observations"] for a in data["per_agent"]] == pair(row["|O_1|,|O_2|"]), name
        assert data["discount"] == float(row["discount in file"]), name
        assert data["joint_actions"] == int(row["joint |A|"]), name
        assert math.prod(a["observations"] for a in data["per_agent"]) == int(row["joint |O|"]), name
        assert data["horizon"] == pipeline.DPOMDP_HORIZON
        checked += 1
    assert checked == len(files) - 1


@pytest.mark.benchmarks
def test_the_round_trip_list_is_complete(benchmarks_dir: Path) -> None:
    folder = benchmarks_dir / "dpomdp"
    table = sizes_table((folder / "SOURCES.md").read_text(encoding="utf-8"))
    small = {
        name
        for name, row in table.items()
        if name != "example.dpomdp" and int(row["|S|"]) * int(row["joint |A|"]) <= ROUND_TRIP_LIMIT
    }
    assert small == set(names(ROUND_TRIP))


@pytest.mark.benchmarks
@pytest.mark.parametrize("name", ROUND_TRIP)
def test_benchmark_import_compiles_to_the_same_tensors(
    benchmarks_dir: Path, tmp_path: Path, name: str
) -> None:
    source = benchmarks_dir / "dpomdp" / name
    flat = read_dpomdp(source)
    assert flat.n_states * flat.n_joint_actions <= ROUND_TRIP_LIMIT
    out = tmp_path / f"{Path(name).stem}.mdp"
    result = invoke("import", source, "-o", out, "--no-verify")  # compiled here instead
    assert result.exit_code == 0, result.output
    assert out.read_text().startswith("// ")
    assert_same_tensors(compile_text(out), flat)


@pytest.mark.benchmarks
@pytest.mark.parametrize("name", names(ROUND_TRIP))
def test_benchmark_import_export_import_is_exact(benchmarks_dir: Path, tmp_path: Path, name: str) -> None:
    source = benchmarks_dir / "dpomdp" / name
    out = tmp_path / "again.dpomdp"
    result = invoke("export", source, "-o", out, "--horizon", "3")
    assert result.exit_code == 0, result.output
    assert result.stderr == ""  # one-step options, no initial observation: nothing is lost
    first, again = read_dpomdp(source), read_dpomdp(out)
    assert again.n_actions == first.n_actions and again.n_observations == first.n_observations
    assert again.discount == first.discount
    for key in ("T", "O", "R", "b0"):
        np.testing.assert_array_equal(getattr(again, key), getattr(first, key), err_msg=key)


@pytest.mark.benchmarks
def test_dectiger_import_reads_like_the_hand_written_domain(benchmarks_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "dectiger.mdp"
    assert invoke("import", benchmarks_dir / "dpomdp" / "dectiger.dpomdp", "-o", out).exit_code == 0
    text = out.read_text()
    for line in (
        "type State = {tiger_left, tiger_right};",
        "action open_left;",
        "  when does(agent1, listen) and does(agent2, listen) -> skip;",
        "  else -> s := uniform;",
        "  initially -> hear_left;",
        "  when s == tiger_left and does(agent1, listen) and does(agent2, listen) -> "
        "{hear_left: 0.85, hear_right: 0.15};",
        "  (listen, listen) -> -2,",
    ):
        assert line in text, line
    # solving the imported text gives the published optimum
    solved = invoke(
        "solve", out, "--algorithm", "o-dp", "--horizon", "3", "-o", tmp_path / "p.json", "--json"
    )
    assert solved.exit_code == 0, solved.output
    assert json.loads(solved.stdout)["value"] == pytest.approx(5.190812, abs=1e-6)
