"""``macdec solve`` and ``macdec simulate``, the library calls under them (pipeline.load_model_any,
macdec_dsl.solve), and the model files they read and write (the ``.npz`` table sidecar, atomic
writes with mode 0o644)."""

from __future__ import annotations

import gzip
import hashlib
import json
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from macdec_dsl import pipeline
from macdec_dsl import solve as solve_module
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.model import load_model, save_model, tables_path, write_atomic
from macdec_dsl.policy import load_policy, validate_policy
from macdec_dsl.solve import solve

runner = CliRunner()

TIGER_H3 = 5.190812  # published optimal value of Dec-Tiger, horizon 3
TINY_DPOMDP = """\
agents: 2
discount: 1
values: reward
states: left right
start:
uniform
actions:
wait act
wait act
observations:
hear quiet
hear quiet
T: * :
identity
O: * :
uniform
R: act act : left : * : * : 10
R: wait act : right : * : * : -1
"""


def invoke(*args: str | Path, env: dict[str, str] | None = None) -> Result:
    return runner.invoke(app, [str(a) for a in args], env=env)


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(scope="module")
def tiger_model(domains_dir: Path):  # type: ignore[no-untyped-def]
    return pipeline.compile_path(domains_dir / "dectiger.mdp")


@pytest.fixture
def dectiger(domains_dir: Path) -> Path:
    return domains_dir / "dectiger.mdp"


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.dpomdp"
    path.write_text(TINY_DPOMDP, encoding="utf-8")
    return path


# ---- help ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["solve", "simulate", "import", "export", "compile"])
def test_every_command_has_help_with_examples(command: str) -> None:
    result = invoke(command, "--help")
    assert result.exit_code == 0, result.output
    assert "Example" in result.stdout
    assert f"macdec {command} " in result.stdout


def test_top_level_help_shows_the_new_commands() -> None:
    result = invoke("--help")
    assert result.exit_code == 0
    for text in ("solve", "simulate", "import", "export", "macdec solve domains/dectiger.mdp"):
        assert text in result.stdout


# ---- pipeline.load_model_any ---------------------------------------------------------------------


def test_load_model_any_reads_every_kind(dectiger: Path, tiny: Path, tmp_path: Path) -> None:
    domain = pipeline.load_model_any(dectiger)
    assert (domain.name, domain.horizon, domain.n_states) == ("dectiger", 3, 2)
    imported = pipeline.load_model_any(tiny)
    assert imported.horizon == pipeline.DPOMDP_HORIZON == 2  # a .dpomdp file has no horizon
    assert pipeline.load_model_any(tiny, horizon=5).horizon == 5
    assert pipeline.load_model_any(dectiger, horizon=4).horizon == 4
    saved = tmp_path / "tiny.model.json"
    save_model(imported, saved)
    again = pipeline.load_model_any(saved)
    assert again.content_hash() == imported.content_hash()
    gz = tmp_path / "tiny.dpomdp.gz"
    gz.write_bytes(gzip.compress(TINY_DPOMDP.encode()))
    zipped = pipeline.load_model_any(gz)
    assert zipped.name == "tiny" and zipped.source_hash == imported.source_hash
    np.testing.assert_array_equal(zipped.tables["T"], imported.tables["T"])


def test_load_model_any_errors(tmp_path: Path) -> None:
    with pytest.raises(MacdecError, match="unknown kind of model file"):
        pipeline.load_model_any(tmp_path / "x.txt")
    bad = tmp_path / "bad.mdp"
    bad.write_text("domain bad;\nagents a1\n", encoding="utf-8")
    with pytest.raises(MacdecError) as info:
        pipeline.load_model_any(bad)
    assert str(bad) in info.value.sources  # rendered with the offending line
    assert f"{bad}:" in info.value.render()
    with pytest.raises(MacdecError, match="positive integer"):
        pipeline.load_model_any(bad, horizon=0)


def test_model_stem() -> None:
    assert pipeline.model_stem("a/x.dpomdp.gz") == "x"
    assert pipeline.model_stem("x.model.json") == "x"
    assert pipeline.model_stem("x.policy.json") == "x"
    assert pipeline.model_stem("oneDoor_2_7_0.20.dpomdp") == "oneDoor_2_7_0.20"


# ---- the model file: tables in an .npz sidecar ---------------------------------------------------


def test_tables_go_to_a_sidecar_with_its_hash(tiny: Path, tmp_path: Path) -> None:
    model = pipeline.load_model_any(tiny, horizon=3)
    target = tmp_path / "out" / "tiny.model.json"
    save_model(model, target)
    sidecar = tables_path(target)
    assert sidecar == tmp_path / "out" / "tiny.model.npz"
    data = json.loads(target.read_text())
    assert "tables" not in data
    assert data["tables_file"] == {
        "file": "tiny.model.npz",
        "sha256": hashlib.sha256(sidecar.read_bytes()).hexdigest(),
    }
    assert mode_of(target) == 0o644 and mode_of(sidecar) == 0o644
    loaded = load_model(target)
    assert set(loaded.tables) == {"T", "O", "R", "b0"}
    assert all(isinstance(v, np.ndarray) and not v.flags.writeable for v in loaded.tables.values())
    np.testing.assert_array_equal(loaded.tables["T"], np.asarray(model.tables["T"]))
    assert loaded.content_hash() == model.content_hash()
    # the same tables as nested lists hash the same as numpy arrays
    as_lists = model.model_copy(
        update={"tables": {k: np.asarray(v).tolist() for k, v in model.tables.items()}}
    )
    assert as_lists.content_hash() == model.content_hash()


def test_a_changed_or_misplaced_sidecar_is_refused(tiny: Path, tmp_path: Path) -> None:
    target = tmp_path / "tiny.model.json"
    save_model(pipeline.load_model_any(tiny), target)
    sidecar = tables_path(target)
    good = sidecar.read_bytes()
    # another valid .npz, with a different hash
    np.savez_compressed(sidecar, T=np.zeros(1))
    with pytest.raises(MacdecError, match="does not match"):
        load_model(target)
    sidecar.write_bytes(good)
    data = json.loads(target.read_text())
    data["tables_file"]["file"] = "../elsewhere.npz"
    target.write_text(json.dumps(data))
    with pytest.raises(MacdecError, match="file name beside the model"):
        load_model(target)
    data["tables_file"]["file"] = "missing.npz"
    target.write_text(json.dumps(data))
    with pytest.raises(MacdecError, match="cannot read the tables"):
        load_model(target)


def test_a_pickled_sidecar_is_refused(tiny: Path, tmp_path: Path) -> None:
    target = tmp_path / "tiny.model.json"
    save_model(pipeline.load_model_any(tiny), target)
    sidecar = tables_path(target)
    np.savez(sidecar, T=np.array([{"code": 1}], dtype=object), allow_pickle=True)
    data = json.loads(target.read_text())
    data["tables_file"]["sha256"] = hashlib.sha256(sidecar.read_bytes()).hexdigest()
    target.write_text(json.dumps(data))
    with pytest.raises(MacdecError, match="invalid table file"):
        load_model(target)


def test_a_model_without_tables_is_unchanged(dectiger: Path, tmp_path: Path) -> None:
    model = pipeline.load_model_any(dectiger)
    target = tmp_path / "d.model.json"
    save_model(model, target)
    assert not tables_path(target).exists()
    assert "tables_file" not in json.loads(target.read_text())
    assert load_model(target).content_hash() == model.content_hash()


def test_write_atomic_mode_and_no_half_written_file(tmp_path: Path) -> None:
    old = os.umask(0o077)
    try:
        write_atomic(tmp_path / "a.txt", "hello\n")
    finally:
        os.umask(old)
    assert mode_of(tmp_path / "a.txt") == 0o644
    assert (tmp_path / "a.txt").read_text() == "hello\n"
    with pytest.raises(UnicodeEncodeError):
        write_atomic(tmp_path / "a.txt", "half \udc80 written")
    assert (tmp_path / "a.txt").read_text() == "hello\n"  # the old file survives
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]  # no temp file left


# ---- macdec_dsl.solve --------------------------------------------------------------------------


def test_solve_odp_dectiger_h3_is_optimal(tiger_model) -> None:  # type: ignore[no-untyped-def]
    events: list[dict] = []
    policy = solve(tiger_model, "o-dp", horizon=3, progress=events.append)
    assert policy.value is not None and policy.value["kind"] == "exact"
    assert policy.value["value"] == pytest.approx(TIGER_H3, abs=1e-6)
    assert policy.horizon == 3
    planner = policy.planner
    assert planner["algorithm"] == planner["name"] == "o-dp"
    assert planner["time_limited"] is False
    assert planner["horizon"] == 3 and planner["time_limit"] is None and "seconds" not in planner
    validate_policy(policy, tiger_model)
    assert [e["level"] for e in events] == [2, 3]
    assert all(e["algorithm"] == "o-dp" and e["levels"] == 3 and len(e["trees"]) == 2 for e in events)
    json.dumps(policy.model_dump(mode="json"))  # everything stored is JSON


def test_solve_ombdp_stores_its_settings(tiger_model) -> None:  # type: ignore[no-untyped-def]
    events: list[dict] = []
    policy = solve(tiger_model, "o-mbdp", horizon=3, max_trees=3, seed=7, progress=events.append)
    assert policy.planner["name"] == "o-mbdp"
    assert (policy.planner["max_trees"], policy.planner["seed"]) == (3, 7)
    assert policy.value is not None and policy.value["kind"] == "exact"
    exact = evaluate_exact(tiger_model, policy, horizon=3).value
    assert policy.value["value"] == pytest.approx(exact)
    assert policy.value["value"] <= TIGER_H3 + 1e-6
    # first the evaluation decision (Dec-Tiger's kernel: a door opened resets the tiger, 2 next
    # states x 4 joint observations from each of 2 states under 8 joint actions; listening
    # keeps the state, 4 observations: 128 + 8 = 136 entries), then one event per level
    assert events[0]["note"].startswith("evaluation: exact (136 kernel entries in ")
    assert policy.planner["evaluation"]["mode"] == "exact"
    # one event per level of every bottom-up pass (improvement passes follow the first)
    levels = [(e["pass"], e["level"]) for e in events[1:]]
    passes = len(policy.planner["stats"]["pass_values"])
    assert levels == [(p, k) for p in range(1, passes + 1) for k in (1, 2, 3)]
    assert events[-1]["value"] is not None


def test_solve_falls_back_to_monte_carlo(tiger_model, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    policy = solve(tiger_model, "o-dp", horizon=3)
    assert policy.value is not None and policy.value["kind"] == "exact"  # O-DP's own value
    monkeypatch.setattr(solve_module, "exact_feasible", lambda model: False)
    value = solve_module.evaluate(tiger_model, policy, horizon=3, samples=4000, seed=1)
    assert value is not None and value["kind"] == "monte-carlo"
    assert value["episodes"] == 4000 and value["ci95"] > 0
    assert set(value) >= {"mean", "ci95", "episodes"}
    assert abs(value["mean"] - TIGER_H3) < 4 * value["ci95"]


def test_odp_out_of_time_hands_over_to_ombdp(tiger_model) -> None:  # type: ignore[no-untyped-def]
    events: list[dict] = []
    policy = solve(tiger_model, "o-dp", horizon=3, time_limit=1e-6, progress=events.append)
    planner = policy.planner
    assert planner["algorithm"] == "o-dp" and planner["name"] == "o-mbdp"
    assert planner["fallback"] == "o-mbdp" and planner["time_limited"] is True
    assert "time limit" in planner["fallback_reason"]
    validate_policy(policy, tiger_model)
    assert policy.value is not None and policy.value["kind"] == "exact"
    assert any(e.get("fallback") == "o-mbdp" for e in events)


def test_solve_tries_keeps_the_best_seed(tiger_model) -> None:  # type: ignore[no-untyped-def]
    """Dec-Tiger h=4 with one tree per level: O-MBDP's value depends on the seed. Three tries
    from seed 0 plan with seeds 0, 1, 2, compare their exact values and keep seed 2's policy
    (the best of the three); the stored policy is that seed's own."""
    one = {s: solve(tiger_model, "o-mbdp", horizon=4, max_trees=1, seed=s) for s in (0, 1, 2)}
    values = {s: p.value["value"] for s, p in one.items()}  # type: ignore[index]
    assert values[2] > values[1] > values[0]
    events: list[dict] = []
    best = solve(tiger_model, "o-mbdp", horizon=4, max_trees=1, seed=0, tries=3, progress=events.append)
    planner = best.planner
    assert planner["tries"] == 3 and planner["try_seeds"] == [0, 1, 2] and planner["try_chosen"] == 3
    assert planner["try_values"] == pytest.approx([values[0], values[1], values[2]], abs=1e-9)
    assert planner["seed"] == 0 and planner["time_limited"] is False
    assert best.value == {"kind": "exact", "value": pytest.approx(values[2], abs=1e-9), "horizon": 4}
    assert [a.model_dump() for a in best.agents] == [a.model_dump() for a in one[2].agents]
    assert sorted({(e["try"], e["tries"]) for e in events}) == [(1, 3), (2, 3), (3, 3)]
    again = solve(tiger_model, "o-mbdp", horizon=4, max_trees=1, seed=0, tries=3)
    assert again.model_dump(exclude={"planner"}) == best.model_dump(exclude={"planner"})


def test_solve_tries_share_a_time_limit(tiger_model) -> None:  # type: ignore[no-untyped-def]
    """A time limit that passes during the first try leaves the others unplanned."""
    policy = solve(tiger_model, "o-mbdp", horizon=4, max_trees=1, seed=1, tries=3, time_limit=1e-6)
    assert policy.planner["try_seeds"] == [1] and policy.planner["time_limited"] is True
    validate_policy(policy, tiger_model)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"tries": 0}, "tries"),
        ({"algorithm": "o-dp", "tries": 2}, "o-dp does not depend on the seed"),
        ({"algorithm": "greedy"}, "unknown algorithm"),
        ({"horizon": 0}, "horizon"),
        ({"max_trees": 0}, "max_trees"),
        ({"time_limit": 0}, "time limit"),
        ({"samples": 0}, "samples"),
        ({"seed": -1}, "seed"),
    ],
)
def test_solve_rejects_bad_settings(tiger_model, kwargs: dict, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(MacdecError, match=message):
        solve(tiger_model, **kwargs)


# ---- macdec solve --------------------------------------------------------------------------------


def test_cli_solve_json_and_policy_file(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "p" / "tiger.policy.json"
    result = invoke("solve", dectiger, "--algorithm", "o-dp", "--horizon", "3", "-o", out, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["value"] == pytest.approx(TIGER_H3, abs=1e-6)
    assert data["evaluation"]["kind"] == "exact"
    assert (data["algorithm"], data["planner"], data["horizon"], data["output"]) == (
        "o-dp",
        "o-dp",
        3,
        str(out),
    )
    assert data["time_limited"] is False
    assert mode_of(out) == 0o644
    model = pipeline.load_model_any(dectiger)
    policy = load_policy(out, model)  # validated against the model (hash)
    assert policy.value == data["evaluation"]


def test_cli_solve_text_output_and_default_path(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    result = invoke("solve", dectiger, "--horizon", "3", "--max-trees", "2", "--seed", "3")
    assert result.exit_code == 0, result.output
    assert "value " in result.stdout and "(exact)" in result.stdout
    assert "build/dectiger.policy.json" in result.stdout
    policy = load_policy(tmp_path / "build" / "dectiger.policy.json")
    assert (policy.planner["max_trees"], policy.planner["seed"]) == (2, 3)
    # not a terminal: no bar, one plain line per backup level (seconds, memory in use)
    progress = [line for line in result.stderr.splitlines() if line.startswith("o-mbdp h=3: ")]
    line = re.compile(
        r"o-mbdp h=3: level [123]/3 · trees kept [\d,]+, [\d,]+ · best value (—|-?\d+\.\d{6}) · \d+\.\d\d s · [\d,]+ MiB"
    )
    assert progress and all(line.fullmatch(text) for text in progress), result.stderr
    assert progress[-1].startswith("o-mbdp h=3: level 3/3 · trees kept ")
    assert "\x1b" not in result.stderr and "level" not in result.stdout


def test_cli_solve_progress_bar_on_a_terminal(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.policy.json"
    result = invoke(
        "solve", dectiger, "--horizon", "3", "-o", out, env={"TTY_COMPATIBLE": "1", "COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    assert "level 3/3" in result.stderr
    assert "trees kept" in result.stderr
    assert "best value 5.190812" in result.stderr
    assert " MiB" in result.stderr  # the memory in use
    assert "level" not in result.stdout


def test_cli_solve_monte_carlo_prints_the_interval(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A 600-byte budget: the kernel does not fit, O-MBDP plans by Monte Carlo (said on stderr)
    and the value is estimated."""
    result = invoke(
        "solve",
        dectiger,
        "--horizon",
        "3",
        "--samples",
        "500",
        "--max-memory",
        "600",
        "-o",
        tmp_path / "p.json",
    )
    assert result.exit_code == 0, result.output
    assert "±" in result.stdout and "500 episodes" in result.stdout
    assert "evaluation: monte-carlo (the exact transition-observation kernel needs at least" in result.stderr
    assert load_policy(tmp_path / "p.json").planner["evaluation"]["mode"] == "monte-carlo"


def test_cli_solve_time_limit_marks_the_policy(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "p.json"
    result = invoke(
        "solve", dectiger, "--algorithm", "o-dp", "--horizon", "3", "--time-limit", "0.000001", "-o", out
    )
    assert result.exit_code == 0, result.output
    assert "O-MBDP planned instead" in result.stderr
    assert load_policy(out).planner["time_limited"] is True


def test_cli_solve_an_imported_dpomdp_then_simulate_it(tiny: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiny.policy.json"
    result = invoke("solve", tiny, "--algorithm", "o-dp", "--horizon", "3", "-o", out, "--json")
    assert result.exit_code == 0, result.output
    # the state is never observed: both act every step, 10 with probability 1/2 -> 3 x 5
    assert json.loads(result.stdout)["value"] == pytest.approx(15.0)
    # no --horizon: the .dpomdp file is imported with the policy's horizon, so the hash matches
    sim = invoke("simulate", tiny, out, "--episodes", "200", "--exact", "--json")
    assert sim.exit_code == 0, sim.output
    data = json.loads(sim.stdout)
    assert data["horizon"] == 3 and data["exact"] == pytest.approx(15.0)


@pytest.mark.parametrize(
    "args",
    [
        ["--algorithm", "greedy"],
        ["--time-limit", "0"],
        ["--max-trees", "0"],
        ["--horizon", "0"],
        ["--samples", "0"],
        ["--tries", "0"],
    ],
)
def test_cli_solve_usage_errors(dectiger: Path, tmp_path: Path, args: list[str]) -> None:
    out = tmp_path / "never.json"
    result = invoke("solve", dectiger, *args, "-o", out)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert not out.exists()


def test_cli_solve_bad_input_exits_1_without_output(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mdp"
    bad.write_text("domain bad;\nagents a1\ntype Side = {l, r};\n", encoding="utf-8")
    out = tmp_path / "never.json"
    for target in (bad, tmp_path / "missing.mdp", tmp_path / "x.yaml"):
        result = invoke("solve", target, "-o", out)
        assert result.exit_code == 1, result.output
        assert "Traceback" not in result.output
        assert not out.exists()
    assert f"{bad}:3:1: error" in invoke("solve", bad, "-o", out).stderr


def test_cli_solve_too_large_for_odp_is_an_input_error(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "never.json"
    result = invoke("solve", dectiger, "--algorithm", "o-dp", "--horizon", "5", "-o", out)
    assert result.exit_code == 1, result.output
    assert "o-mbdp" in result.stderr and "Traceback" not in result.output
    assert not out.exists()


def test_cli_solve_internal_error_is_one_line(
    dectiger: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("planner exploded\nsecond line")

    monkeypatch.delenv("MACDEC_DEBUG", raising=False)
    monkeypatch.setattr(solve_module, "solve", boom)
    out = tmp_path / "never.json"
    result = invoke("solve", dectiger, "-o", out)
    assert result.exit_code == 3
    assert "internal error: RuntimeError: planner exploded" in result.stderr
    assert "second line" not in result.stderr and "Traceback" not in result.output
    assert not out.exists()


def test_subprocess_solve_dectiger_odp_h3(repo_root: Path, tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "MACDEC_DEBUG"}
    proc = subprocess.run(
        [sys.executable, "-m", "macdec_dsl", "solve", str(repo_root / "domains" / "dectiger.mdp"),
         "--algorithm", "o-dp", "--horizon", "3", "--json"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert abs(data["value"] - TIGER_H3) <= 1e-6
    assert (tmp_path / "build" / "dectiger.policy.json").is_file()


# ---- macdec simulate ------------------------------------------------------------------------------


@pytest.fixture
def tiger_policy(dectiger: Path, tmp_path: Path) -> Path:
    out = tmp_path / "tiger.policy.json"
    result = invoke("solve", dectiger, "--algorithm", "o-dp", "--horizon", "3", "-o", out)
    assert result.exit_code == 0, result.output
    return out


def test_cli_simulate_summary(dectiger: Path, tiger_policy: Path) -> None:
    result = invoke("simulate", dectiger, tiger_policy, "--episodes", "20000", "--seed", "1", "--exact")
    assert result.exit_code == 0, result.output
    out = result.stdout
    assert "±" in out and "95% CI" in out and "20,000 episodes" in out
    assert "episodes/s" in out and "agent-steps/s" in out
    assert "exact value: 5.190812" in out


def test_cli_simulate_json_agrees_with_exact(dectiger: Path, tiger_policy: Path) -> None:
    result = invoke("simulate", dectiger, tiger_policy, "--episodes", "20000", "--exact", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["exact"] == pytest.approx(TIGER_H3, abs=1e-6)
    assert abs(data["mean"] - data["exact"]) < 4 * data["ci95"]
    assert data["episodes"] == 20000 and data["horizon"] == 3 and data["seed"] == 0
    assert data["agent_steps"] == 20000 * 3 * 2
    assert data["episodes_per_second"] > 0 and data["agent_steps_per_second"] > 0
    again = json.loads(invoke("simulate", dectiger, tiger_policy, "--episodes", "20000", "--json").stdout)
    assert again["mean"] == data["mean"]  # same seed, same episodes


def test_cli_simulate_heuristic(dectiger: Path) -> None:
    result = invoke("simulate", dectiger, "heuristic", "--episodes", "100", "--exact", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    # the Dec-Tiger heuristic always listens: -2 per step, 3 steps
    assert data["mean"] == pytest.approx(-6.0) and data["exact"] == pytest.approx(-6.0)
    assert data["policy"] == "heuristic"


def test_cli_simulate_trace_jsonl(dectiger: Path, tiger_policy: Path, tmp_path: Path) -> None:
    trace = tmp_path / "traces" / "tiger.jsonl"
    result = invoke(
        "simulate", dectiger, tiger_policy, "--episodes", "50", "--trace", trace, "--trace-episodes", "4"
    )
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in trace.read_text().splitlines()]
    assert len(rows) == 4 * 3
    assert [(r["episode"], r["t"]) for r in rows] == [(e, t) for e in range(4) for t in range(3)]
    for row in rows:
        assert isinstance(row["reward"], float)
        assert [a["agent"] for a in row["agents"]] == ["a1", "a2"]
        assert all({"option", "action", "observation"} <= set(a) for a in row["agents"])
    assert mode_of(trace) == 0o644
    assert str(trace) in result.stdout


def test_cli_simulate_refuses_a_policy_of_another_model(tiger_policy: Path, domains_dir: Path) -> None:
    result = invoke("simulate", domains_dir / "broadcast.mdp", tiger_policy, "--episodes", "10")
    assert result.exit_code == 1, result.output
    assert "invalid policy" in result.stderr and "Traceback" not in result.output


def test_cli_simulate_bad_inputs(dectiger: Path, tmp_path: Path, tiny: Path) -> None:
    missing = invoke("simulate", dectiger, tmp_path / "nope.json")
    assert missing.exit_code == 1 and "cannot read policy" in missing.stderr
    not_policy = tmp_path / "x.json"
    not_policy.write_text("{}", encoding="utf-8")
    assert invoke("simulate", dectiger, not_policy).exit_code == 1
    no_heuristic = invoke("simulate", tiny, "heuristic")
    assert no_heuristic.exit_code == 1 and "no heuristic" in no_heuristic.stderr
    assert invoke("simulate", dectiger, "heuristic", "--episodes", "0").exit_code == 2
    trace = tmp_path / "t.jsonl"
    short = invoke("simulate", dectiger, "heuristic", "--horizon", "0", "--trace", trace)
    assert short.exit_code == 2 and not trace.exists()


def test_cli_solve_passes_reach_the_staged_planner(domains_dir: Path, tmp_path: Path) -> None:
    """--passes N on a model planned in stages: N passes are planned, the best one is kept and
    the policy file records the setting and each pass's value."""
    out = tmp_path / "p.json"
    model = domains_dir / "warehouse_nocomm2.mdp"
    args = ("--stages", "2", "--passes", "2", "--samples", "200", "-o", out, "--json")
    result = invoke("solve", model, *args)
    assert result.exit_code == 0, result.output
    settings = json.loads(result.stdout)["settings"]
    assert settings["stage_effort"]["passes"] == 2
    stats = settings["stats"]
    assert len(stats["pass_values"]) == 2 and stats["pass_chosen"] in (1, 2)
    best = stats["pass_values"][stats["pass_chosen"] - 1]
    assert best == max(stats["pass_values"])
    assert json.loads(out.read_text())["planner"]["stage_effort"]["passes"] == 2


def test_cli_solve_tries(dectiger: Path, tmp_path: Path) -> None:
    """--tries N: the policy file and --json record each try's seed and value and the one kept;
    asking it of O-DP is an input error with no output written."""
    out = tmp_path / "p.json"
    args = ("--horizon", "4", "--max-trees", "1", "--seed", "1", "--tries", "3", "-o", out, "--json")
    result = invoke("solve", dectiger, *args)
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    settings = data["settings"]
    assert settings["try_seeds"] == [1, 2, 3] and settings["try_chosen"] == 2
    assert data["value"] == pytest.approx(settings["try_values"][1], abs=1e-9)
    assert data["value"] == pytest.approx(max(settings["try_values"]), abs=1e-9)
    assert json.loads(out.read_text())["planner"]["tries"] == 3
    text = invoke("solve", dectiger, *args[:-1])
    assert text.exit_code == 0 and "best of 3 tries: seed 2" in text.stdout
    refused = tmp_path / "never.json"
    odp = invoke("solve", dectiger, "--algorithm", "o-dp", "--tries", "2", "-o", refused)
    assert (
        odp.exit_code == 1 and "does not depend on the seed" in odp.output and "Traceback" not in odp.output
    )
    assert not refused.exists()


def test_cli_simulate_by_case(dectiger: Path, tmp_path: Path) -> None:
    """--by tiger: the value in each case of the initial draw of the tiger, with --exact the
    exact values (O-MBDP's seed-2 h=4 policy with one tree per level is worth 6.99599421875
    with the tiger left and 0.112420625 right), also for the generated controllers; an unknown name
    is an input error, nothing written."""
    policy = tmp_path / "t4.json"
    made = invoke("solve", dectiger, "--horizon", "4", "--max-trees", "1", "--seed", "2", "-o", policy)
    assert made.exit_code == 0, made.output
    result = invoke("simulate", dectiger, policy, "--by", "tiger", "--exact", "-n", "2000", "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    cases = data["by_case"]
    assert [(c["case"], c["probability"], c["values"]) for c in cases] == [
        ("tiger=left", 0.5, {"tiger": "left"}),
        ("tiger=right", 0.5, {"tiger": "right"}),
    ]
    assert [c["exact"] for c in cases] == pytest.approx([6.99599421875, 0.112420625], abs=1e-9)
    assert data["exact"] == pytest.approx(0.5 * 6.99599421875 + 0.5 * 0.112420625, abs=1e-9)
    for c in cases:
        assert abs(c["mean"] - c["exact"]) < 4 * c["ci95"]
    text = invoke("simulate", dectiger, policy, "--by", "tiger", "--exact", "-n", "2000")
    assert "  tiger=left (probability 0.5): " in text.stdout and "; exact 6.995994" in text.stdout
    folder = tmp_path / "controllers"
    assert invoke("codegen", policy, "--model", dectiger, "-o", folder).exit_code == 0
    run = invoke("simulate", dectiger, "--controllers", folder, "--by", "tiger", "-n", "2000", "--json")
    assert run.exit_code == 0, run.output  # the generated code runs in each case's model
    for ran, c in zip(json.loads(run.stdout)["by_case"], cases, strict=True):
        assert ran["case"] == c["case"] and abs(ran["mean"] - c["exact"]) < 4 * ran["ci95"]
    trace = tmp_path / "never.jsonl"
    bad = invoke("simulate", dectiger, policy, "--by", "tigre", "--trace", trace)
    assert bad.exit_code == 1 and "no state variable or family named 'tigre'" in bad.output
    assert "Traceback" not in bad.output and not trace.exists()


def test_solve_gdice_from_the_cli(dectiger: Path, tmp_path: Path) -> None:
    """--algorithm g-dice runs the controller search with its own flags; the written policy is
    a valid fsc whose recorded value is its exact value; a second run is byte-identical."""
    out = tmp_path / "g.policy.json"
    args = ["solve", dectiger, "--algorithm", "g-dice", "--horizon", "4", "--nodes", "4"]
    args += ["--samples", "20", "--episodes", "40", "--elite", "4", "--iterations", "4", "-o", out]
    result = invoke(*args, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["planner"] == "g-dice" and report["evaluation"]["kind"] == "exact"
    settings = report["settings"]
    assert (settings["nodes"], settings["samples"], settings["episodes"]) == (4, 20, 40)
    model = pipeline.load_model_any(dectiger, horizon=4)
    policy = load_policy(out, model)
    assert {a.kind for a in policy.agents} == {"fsc"}
    exact = evaluate_exact(model, policy, horizon=4).value
    assert report["value"] == pytest.approx(exact, abs=1e-9)
    first = policy.model_dump(exclude={"planner"})
    assert invoke(*args).exit_code == 0
    assert load_policy(out, model).model_dump(exclude={"planner"}) == first


def test_gdice_polish_flag_reaches_the_local_search(dectiger: Path, tmp_path: Path) -> None:
    """--polish N runs N sweeps of the local search (recorded in the stats), --polish 0 none;
    the help's g-dice defaults are GDiceSettings'."""
    from macdec_dsl.planners.gdice import GDiceSettings

    base = ["solve", dectiger, "--algorithm", "g-dice", "--horizon", "3", "--nodes", "3"]
    base += ["--samples", "10", "--episodes", "20", "--iterations", "2", "--json"]
    stats = {}
    for sweeps in (0, 1):
        result = invoke(*base, "--polish", str(sweeps), "-o", tmp_path / f"p{sweeps}.json")
        assert result.exit_code == 0, result.output
        stats[sweeps] = json.loads(result.stdout)["settings"]["stats"]
    assert "polish" not in stats[0] and stats[1]["polish"]["sweeps"] == 1
    import typer.main

    from macdec_dsl.cli import app

    solve = typer.main.get_command(app).commands["solve"]  # type: ignore[attr-defined]
    helps = {param.name: param.help or "" for param in solve.params}
    defaults = GDiceSettings()
    for name in ("nodes", "episodes", "elite", "iterations", "polish"):
        assert helps[name].endswith(f"[default: {getattr(defaults, name)}]."), (name, helps[name])


def test_gdice_flags_are_refused_for_other_planners(dectiger: Path, tmp_path: Path) -> None:
    out = tmp_path / "p.json"
    result = invoke("solve", dectiger, "--algorithm", "o-mbdp", "--nodes", "3", "--elite", "2", "-o", out)
    assert result.exit_code == 2 and "--nodes, --elite are g-dice options" in result.output
    assert not out.exists()


def test_auto_picks_the_planner_by_the_model_and_by_the_options(
    dectiger: Path, domains_dir: Path, tmp_path: Path
) -> None:
    """auto (the default): o-mbdp where every option lasts one step, g-dice where options last
    several; an option of one planner picks that planner. The choice is recorded with why."""
    from macdec_dsl.planners.registry import choose_algorithm
    from macdec_dsl.solve import solve

    tiger = pipeline.load_model_any(dectiger, horizon=3)
    assert choose_algorithm(tiger)[0] == "o-mbdp"
    assert choose_algorithm(pipeline.compile_path(domains_dir / "meeting_grid.mdp"))[0] == "g-dice"
    assert choose_algorithm(pipeline.compile_path(domains_dir / "warehouse_nocomm.mdp"))[0] == "g-dice"
    policy = solve(tiger)
    assert policy.planner["name"] == "o-mbdp" and policy.planner["chosen_by"].startswith("auto: every option")
    assert policy.value is not None and policy.value["value"] == pytest.approx(TIGER_H3, abs=1e-6)
    out = tmp_path / "p.json"
    args = ["--horizon", "3", "--nodes", "3", "--samples", "10", "--episodes", "20", "--iterations", "2"]
    result = invoke("solve", dectiger, *args, "-o", out, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["planner"] == "g-dice"
    assert report["settings"]["chosen_by"] == (
        "auto: g-dice options given (--nodes, --episodes, --iterations)"
    )


def test_two_solves_write_byte_identical_policy_files(
    dectiger: Path, domains_dir: Path, tmp_path: Path
) -> None:
    """No wall-clock figure is stored: the same inputs and seed give the same file (O-MBDP on
    Dec-Tiger, and the staged planner on the two-robot warehouse); the time goes to the output."""
    cases = [
        (dectiger, ["--horizon", "4"]),
        (domains_dir / "warehouse_nocomm2.mdp", ["-a", "o-mbdp", "--stages", "1", "--samples", "200"]),
    ]
    for model, args in cases:
        first, second = tmp_path / "a.json", tmp_path / "b.json"
        one = invoke("solve", model, *args, "-o", first, "--json")
        assert one.exit_code == 0, one.output
        assert invoke("solve", model, *args, "-o", second).exit_code == 0
        assert first.read_bytes() == second.read_bytes()
        assert b"seconds" not in first.read_bytes()
        assert json.loads(one.stdout)["seconds"] > 0
