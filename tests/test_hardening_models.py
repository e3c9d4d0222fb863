"""Tampered compiled models and policies: refused with a clear error (exit 1), never a wrong
value (exit 0) nor an internal error (exit 3).

The corpus is data: each entry names a JSON path in the compiled Dec-Tiger model (``*`` applies
to every element of a list), the value written there, and the substring the error must contain.
Model files carry no content hash of their own, so the tampered files below are exactly what a
buggy tool or an attacker would produce; the validator is what refuses them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from macdec_dsl import pipeline
from macdec_dsl.cli import app
from macdec_dsl.errors import MacdecError
from macdec_dsl.model import load_model, save_model
from macdec_dsl.policy import heuristic_policy, load_policy
from macdec_dsl.validate import MAX_IR_DEPTH

runner = CliRunner()

DECTIGER_H3 = 5.190812  # published optimum (GMAA*-ICE)

REWARD = ("rewards", 0, "value")
INIT_TABLE = ("init", 0, "table")
RESET_BRANCHES = ("rules", 0, "effects", 0, "clauses", 0, "branches")
OBS_CASE0 = ("observations", 0, "cases", 0, "value")


def nested(depth: int) -> list[Any]:
    """A value expression ``depth`` levels deep: neg(neg(...(1)))."""
    ir: list[Any] = ["c", 1]
    for _ in range(depth - 1):
        ir = ["neg", ir]
    return ir


# (id, JSON path, new value, expected message)
MODEL_CORPUS: list[tuple[str, tuple[Any, ...], Any, str]] = [
    # item 2: values that used to be accepted silently
    ("init-sums-to-2", INIT_TABLE, [[[0], 1.0], [[1], 1.0]], "initial distribution: probabilities sum to 2"),
    (
        "init-sums-to-0.6",
        INIT_TABLE,
        [[[0], 0.3], [[1], 0.3]],
        "initial distribution: probabilities sum to 0.6",
    ),
    (
        "init-negative",
        INIT_TABLE,
        [[[0], 1.5], [[1], -0.5]],
        "initial distribution: probability outside [0, 1]",
    ),
    ("init-empty", ("init",), [], "every state variable must be in exactly one group"),
    ("init-group-empty", INIT_TABLE, [], "initial distribution: a group without rows"),
    ("discount-2", ("discount",), 2.0, "discount 2.0 must be a number in [0, 1]"),
    ("discount-negative", ("discount",), -1, "discount -1.0 must be a number in [0, 1]"),
    ("discount-nan", ("discount",), float("nan"), "discount nan must be a number in [0, 1]"),
    ("discount-inf", ("discount",), float("inf"), "discount inf must be a number in [0, 1]"),
    (
        "branch-negative",
        RESET_BRANCHES,
        [
            {"prob": ["c", 2.0], "writes": [{"var": 0, "value": ["uniform"]}]},
            {"prob": ["c", -1.0], "writes": []},
        ],
        "rule reset: branch: probability outside [0, 1]",
    ),
    (
        "branch-sum",
        RESET_BRANCHES,
        [
            {"prob": ["c", 0.5], "writes": [{"var": 0, "value": ["uniform"]}]},
            {"prob": ["c", 0.3], "writes": []},
        ],
        "rule reset: branch: probabilities sum to 0.8",
    ),
    ("single-branch-half", (*RESET_BRANCHES, 0, "prob"), ["c", 0.5], "branch: probabilities sum to 0.5"),
    (
        "dist-sum",
        OBS_CASE0,
        ["dist", [[["c", 0], ["c", 0.85]], [["c", 1], ["c", 0.85]]]],
        "observation: distribution: probabilities sum to 1.7",
    ),
    (
        "dist-negative",
        OBS_CASE0,
        ["dist", [[["c", 0], ["c", 1.5]], [["c", 1], ["c", -0.5]]]],
        "observation: distribution: probability outside [0, 1]",
    ),
    ("dist-empty", OBS_CASE0, ["dist", []], "a distribution takes a non-empty list"),
    (
        "dist-value-out-of-domain",
        OBS_CASE0,
        ["dist", [[["c", 7], ["c", 1.0]]]],
        "value 7 is outside the domain (size 2)",
    ),
    (
        "stop-above-1",
        ("agents", 0, "options", 0, "stop"),
        [2.0, 1.0],
        "termination probability outside [0, 1]",
    ),
    ("horizon-0", ("horizon",), 0, "horizon 0 must be an integer >= 1"),
    ("horizon-negative", ("horizon",), -3, "horizon -3 must be an integer >= 1"),
    ("horizon-float", ("horizon",), 3.5, "Input should be a valid integer"),
    ("horizon-bool", ("horizon",), True, "Input should be a valid integer"),
    ("horizon-string", ("horizon",), "3", "Input should be a valid integer"),
    ("version-true", ("version",), True, "model format version True is not supported"),
    ("version-float", ("version",), 1.0, "model format version 1.0 is not supported"),
    ("init-prob-string", (*INIT_TABLE, 0, 1), "0.5", "Input should be a valid number"),
    # item 3: malformed IR that used to be internal errors
    ("arity-plus", REWARD, ["+", ["c", 1]], "operation '+' takes 2 argument(s), got 1"),
    ("arity-if", REWARD, ["if", ["c", True]], "operation 'if' takes 3 argument(s), got 1"),
    ("arity-not", REWARD, ["not", ["c", True], ["c", True]], "operation 'not' takes 1 argument(s), got 2"),
    ("arity-c", REWARD, ["c"], "operation 'c' takes 1 argument(s), got 0"),
    ("op-o", REWARD, ["o"], "operation 'o' is only meaningful in a heuristic"),
    ("op-first", REWARD, ["first"], "operation 'first' is only meaningful in a heuristic"),
    ("op-after", REWARD, ["after", [0]], "operation 'after' is only meaningful in a heuristic"),
    ("op-unknown", REWARD, ["pow", ["c", 2], ["c", 3]], "unknown operation 'pow'"),
    ("op-empty", REWARD, [], "malformed expression"),
    ("op-not-a-list", REWARD, 3, "malformed expression"),
    ("const-string", REWARD, ["c", "x"], "bad constant 'x'"),
    ("const-null", REWARD, ["c", None], "bad constant None"),
    ("const-list", REWARD, ["c", [1]], "bad constant [1]"),
    ("const-nan", REWARD, ["c", float("nan")], "bad constant nan"),
    ("const-huge", REWARD, ["c", 10**30], "bad constant 1000000000000000000000000000000"),
    (
        "dist-huge-int",
        OBS_CASE0,
        ["dist", [[["c", 10**30], ["c", 1.0]]]],
        "bad constant 1000000000000000000000000000000",
    ),
    ("var-out-of-range", REWARD, ["s", 5], "variable index 5 out of range"),
    ("var-bool-index", REWARD, ["s", True], "variable index True out of range"),
    ("agent-out-of-range", REWARD, ["a", 9, [0]], "agent index 9 out of range"),
    ("action-not-a-list", REWARD, ["a", 0, 1], "action index out of range"),
    ("gather-bad-source", REWARD, ["g", [0], ["c", 0], "x"], "gather must read 's' or 'n'"),
    ("tab-unknown", REWARD, ["tab", "R", [["s", 0]]], "unknown table 'R'"),
    ("dist-as-value", REWARD, ["uniform"], "distribution 'uniform' used as a value"),
    ("uniform-args", OBS_CASE0, ["uniform", 3], "operation 'uniform' takes no argument"),
    ("deep-ir", REWARD, nested(MAX_IR_DEPTH + 20), f"expression nested deeper than {MAX_IR_DEPTH} levels"),
    ("deep-ir-5000", REWARD, nested(5000), "JSON nested more than"),
    (
        "no-option-legal",
        ("agents", 0, "options", "*", "init"),
        [False, False],
        "agent a1: no option can start",
    ),
    # found by the fuzzing campaign (tests/fuzzing.py, bench/fuzz.py)
    (
        "obs-member-twice",
        ("observations", 0, "members"),
        [[0, 0], [0, 0]],
        "every observation variable of every agent must be drawn by exactly one observation function",
    ),
    (
        "obs-member-missing",
        ("observations", 1, "members"),
        [[0, 0]],
        "every observation variable of every agent must be drawn by exactly one observation function",
    ),
    (
        "effect-without-clauses",
        ("rules", 0, "effects", 0, "clauses"),
        [],
        "rule reset: an effect without clauses",
    ),
    ("agent-name-twice", ("agents", 1, "name"), "a1", "two agents are named 'a1'"),
    (
        "option-name-twice",
        ("agents", 0, "options", 1, "name"),
        "listen",
        "two options of agent a1 are named 'listen'",
    ),
    (
        "action-name-twice",
        ("agents", 1, "actions", 2),
        "listen",
        "two actions of agent a2 are named 'listen'",
    ),
    ("const-over-2-53", REWARD, ["c", 2.0**53 * 2], "bad constant 1.8014398509481984e+16"),
    (  # 2^32 * 2^32 wraps around to 0 in int64: a reward of 0, exit 0, before the bound check
        "int-product-over-2-53",
        REWARD,
        ["*", ["*", ["c", 2**32], ["c", 2**32]], ["+", ["s", 0], ["c", 1]]],
        "the integer expression ['*', ['c', 4294967296], ['c', 4294967296]] is "
        "18,446,744,073,709,551,616, more than 2**53 (the engine computes it in int64)",
    ),
    (
        "int-reward-over-2-53",
        REWARD,
        ["*", ["c", 2**53], ["+", ["s", 0], ["c", 1]]],
        "can reach 18,014,398,509,481,984 in magnitude, more than 2**53",
    ),
    (
        "stop-zeros",
        ("agents", 0, "options", "*"),
        {"stop": [0.0, 0.0], "terminal": []},
        "option listen: it never terminates",
    ),
]


def mutate(data: Any, path: tuple[Any, ...], value: Any) -> None:
    """Set ``data[path] = value`` (``*``: every element); a dict value at a dict is merged.
    ``value`` is not copied (the 5,000-deep one cannot be deep-copied); the tests only dump it."""
    *parents, last = path
    targets = [data]
    for key in parents:
        targets = [t[k] for t in targets for k in (range(len(t)) if key == "*" else [key])]
    for t in targets:
        for k in range(len(t)) if last == "*" else [last]:
            if isinstance(value, dict) and isinstance(t[k], dict):
                t[k].update(value)
            else:
                t[k] = value  # shared, never mutated


def write_json(path: Path, data: Any) -> Path:
    import sys

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 20_000))  # json.dumps of the 5,000-deep reproducer
    try:
        path.write_text(json.dumps(data), encoding="utf-8")
    finally:
        sys.setrecursionlimit(limit)
    return path


def assert_refused(args: list[str], expected: str) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code == 1, (result.exit_code, result.output, result.exception)
    assert expected in result.output, result.output
    assert "Traceback" not in result.output
    assert "bug in macdec" not in result.output


@pytest.fixture(scope="module")
def model_file(tmp_path_factory: pytest.TempPathFactory, domains_dir: Path) -> Path:
    path = tmp_path_factory.mktemp("model") / "dectiger.model.json"
    save_model(pipeline.compile_path(domains_dir / "dectiger.mdp"), path)
    return path


@pytest.fixture(scope="module")
def policy_file(model_file: Path) -> Path:
    path = model_file.with_name("dectiger.h3.policy.json")
    result = runner.invoke(
        app, ["solve", str(model_file), "--algorithm", "o-dp", "--horizon", "3", "-o", str(path)]
    )
    assert result.exit_code == 0, result.output
    return path


def test_untampered_model_loads_and_gives_the_optimum(model_file: Path, policy_file: Path) -> None:
    model = load_model(model_file)
    assert model.horizon == 3 and model.discount == 1.0
    result = runner.invoke(
        app, ["simulate", str(model_file), str(policy_file), "--exact", "--episodes", "100"]
    )
    assert result.exit_code == 0, result.output
    assert f"exact value: {DECTIGER_H3:.6f}" in result.output


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [pytest.param(p, v, e, id=name) for name, p, v, e in MODEL_CORPUS],
)
def test_tampered_model_is_refused(
    model_file: Path, tmp_path: Path, path: tuple[Any, ...], value: Any, expected: str
) -> None:
    data = json.loads(model_file.read_text(encoding="utf-8"))
    mutate(data, path, value)
    tampered = write_json(tmp_path / "dectiger.model.json", data)
    with pytest.raises(MacdecError) as info:
        load_model(tampered)
    assert expected in str(info.value)
    assert_refused(["simulate", str(tampered), "heuristic", "--exact", "--episodes", "10"], expected)


def deep_text(depth: int) -> str:
    return "[" * depth + "]" * depth


def test_model_nested_100000_deep_is_refused(model_file: Path, tmp_path: Path) -> None:
    text = model_file.read_text(encoding="utf-8")
    data = json.loads(text)
    data["rewards"][0]["value"] = "@DEEP@"
    tampered = tmp_path / "deep.model.json"
    tampered.write_text(json.dumps(data).replace('"@DEEP@"', deep_text(100_000)), encoding="utf-8")
    with pytest.raises(MacdecError, match="JSON nested more than"):
        load_model(tampered)
    assert_refused(["simulate", str(tampered), "heuristic", "--exact"], "JSON nested more than")
    whole = tmp_path / "whole.model.json"
    whole.write_text(deep_text(100_000), encoding="utf-8")
    assert_refused(["simulate", str(whole), "heuristic", "--exact"], "JSON nested more than")


# (id, JSON path, new value, expected message) on the solved Dec-Tiger h=3 policy
POLICY_CORPUS: list[tuple[str, tuple[Any, ...], Any, str]] = [
    ("version-true", ("version",), True, "policy format version True is not supported"),
    ("horizon-0", ("horizon",), 0, "horizon 0 must be >= 1"),
    ("horizon-bool", ("horizon",), True, "Input should be a valid integer"),
    ("node-not-int", ("agents", 0, "start", "0"), 0.5, "Input should be a valid integer"),
    ("deep", ("planner",), {"x": nested(5000)}, "JSON nested more than"),
    (
        "horizon-over-the-limit",
        ("horizon",),
        10**30,
        "invalid policy file: the horizon 1,000,000,000,000,000,000,000,000,000,000 is over the limit "
        "of 100,000 primitive steps",
    ),
]


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [pytest.param(p, v, e, id=name) for name, p, v, e in POLICY_CORPUS],
)
def test_tampered_policy_is_refused(
    model_file: Path, policy_file: Path, tmp_path: Path, path: tuple[Any, ...], value: Any, expected: str
) -> None:
    data = json.loads(policy_file.read_text(encoding="utf-8"))
    mutate(data, path, value)
    tampered = write_json(tmp_path / "p.policy.json", data)
    with pytest.raises(MacdecError) as info:
        load_policy(tampered)
    assert expected in str(info.value)
    assert_refused(["simulate", str(model_file), str(tampered), "--exact"], expected)


def test_policy_nested_100000_deep_is_refused(model_file: Path, tmp_path: Path) -> None:
    tampered = tmp_path / "deep.policy.json"
    tampered.write_text('{"format": "macdec-policy", "version": 1, "x": ' + deep_text(100_000) + "}")
    with pytest.raises(MacdecError, match="JSON nested more than"):
        load_policy(tampered)
    assert_refused(["simulate", str(model_file), str(tampered), "--exact"], "JSON nested more than")


@pytest.mark.parametrize("key", ["horizon", "discount"])
def test_integer_of_5000_digits_is_refused(model_file: Path, tmp_path: Path, key: str) -> None:
    """Python's JSON parser refuses integers of more than 4,300 digits with a ValueError (found
    by the fuzzing campaign: an internal error before)."""
    data = json.loads(model_file.read_text(encoding="utf-8"))
    data[key] = "@BIG@"
    tampered = tmp_path / "big.model.json"
    tampered.write_text(json.dumps(data).replace('"@BIG@"', "1" + "0" * 5000), encoding="utf-8")
    assert_refused(["simulate", str(tampered), "heuristic"], "it holds an integer of more than 4,300 digits")


def test_long_values_are_cut_in_messages(model_file: Path, policy_file: Path, tmp_path: Path) -> None:
    """A huge value in a tampered file is shown cut, not echoed whole (found by the campaign)."""
    data = json.loads(policy_file.read_text(encoding="utf-8"))
    data["version"] = {str(k): 0 for k in range(5000)}
    tampered = write_json(tmp_path / "p.policy.json", data)
    result = runner.invoke(app, ["simulate", str(model_file), str(tampered)])
    assert result.exit_code == 1 and "policy format version {'0': 0," in result.output
    assert len(result.output) < 400, result.output


def test_json_null_is_not_a_model(tmp_path: Path) -> None:
    path = tmp_path / "null.model.json"
    path.write_text("null\n")
    assert_refused(["simulate", str(path), "heuristic"], "is not a macdec model file")


def test_sidecar_table_with_recomputed_hash_is_validated(tmp_path: Path) -> None:
    """An imported model's transition table, tampered in its ``.npz`` sidecar whose sha256 was
    recomputed in the JSON: the hash check passes, the probability check refuses it."""
    import hashlib

    import numpy as np

    from macdec_dsl.model import TABLES_KEY, tables_path

    fixture = Path(__file__).parent / "fixtures" / "dpomdp" / "tiny.dpomdp"
    path = tmp_path / "tiny.model.json"
    save_model(pipeline.load_model_any(fixture), path)
    sidecar = tables_path(path)
    with np.load(sidecar) as npz:
        arrays = {key: npz[key] for key in npz.files}
    arrays["T"] = arrays["T"] * 2.0
    np.savez_compressed(sidecar, **arrays)
    data = json.loads(path.read_text(encoding="utf-8"))
    data[TABLES_KEY]["sha256"] = hashlib.sha256(sidecar.read_bytes()).hexdigest()
    write_json(path, data)
    expected = "table 'T': probability rows must be non-negative and sum to 1"
    with pytest.raises(MacdecError, match=expected):
        load_model(path)


# -- rewards beyond the float range: an error (exit 1) wherever a value is reported -------------
POWER = " * ".join(["level"] * 61)  # 99,999^61 is about 1e305: finite, and 1e308 times 1,000
BOOM = """domain boom;
horizon 4;
discount 1;
agents a1, a2;
type Level = 0..99999;
state level : Level;
init level = 99998;
action up { level := min(level + 1, 99999); }
REWARDS
heuristic { else -> up; }
"""
OVERFLOW_HINT = "= hint: scale the rewards down (or bound them with min and max): values are float64"


def boom(tmp_path: Path, rewards: str) -> Path:
    path = tmp_path / "boom.mdp"
    path.write_text(BOOM.replace("REWARDS", rewards), encoding="utf-8")
    return path


@pytest.mark.parametrize("command", ["simulate", "simulate --exact", "solve"])
def test_reward_overflowing_to_inf_is_an_error_at_the_reward(command: str, tmp_path: Path) -> None:
    path = boom(
        tmp_path,
        f"reward fine: 1;\nreward huge: if level == 99999 then 1.5 * {POWER} * level * level else 0;",
    )
    args = {
        "simulate": ["simulate", path, "heuristic", "-n", "10"],
        "simulate --exact": ["simulate", path, "heuristic", "-n", "10", "--exact"],
        "solve": ["solve", path, "-o", tmp_path / "boom.policy.json"],
    }[command]
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and "value: inf" not in result.output
    assert (
        f"{path}:10:8: error: the reward 'huge' is inf at t=1, in state (level=99999) with actions "
        "(a1:up, a2:up): beyond the float range (about 1.8e+308)"
    ) in result.output
    assert OVERFLOW_HINT in result.output
    assert not (tmp_path / "boom.policy.json").exists()


def test_value_overflowing_is_an_error_without_a_single_reward(tmp_path: Path) -> None:
    """Two finite terms whose sum is not, and finite rewards whose sum over the steps is not."""
    from macdec_dsl.exact import evaluate_exact
    from macdec_dsl.overflow import ValueOverflow
    from macdec_dsl.simulate import simulate

    two = pipeline.compile_path(boom(tmp_path, f"reward a: 1000.0 * {POWER};\nreward b: 1000.0 * {POWER};"))
    with pytest.raises(ValueOverflow, match=r"^error: the sum of the reward terms is inf at t=0, in state "):
        simulate(two, heuristic_policy(two), episodes=3)
    steps = pipeline.compile_path(boom(tmp_path, f"reward a: 1000.0 * {POWER};"))
    with pytest.raises(ValueOverflow) as info:
        evaluate_exact(steps, heuristic_policy(steps))
    assert info.value.render() == (
        "error: the exact value is inf: the discounted sum of the rewards is beyond the float range "
        f"(about 1.8e+308)\n  {OVERFLOW_HINT}"
    )
    with pytest.raises(ValueOverflow, match=r"^error: the mean return is inf: "):
        simulate(steps, heuristic_policy(steps), episodes=3)
