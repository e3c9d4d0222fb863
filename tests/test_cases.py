"""cases.py: a model's joint initial draw split into its cases (measures per case)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from macdec_dsl.cases import init_cases
from macdec_dsl.errors import MacdecError
from macdec_dsl.exact import evaluate_exact
from macdec_dsl.pipeline import compile_path
from macdec_dsl.policy import heuristic_policy
from macdec_dsl.simulate import simulate
from macdec_dsl.solve import solve

DOMAINS = Path(__file__).resolve().parent.parent / "domains"


def test_dectiger_cases_add_up_to_the_value_exactly() -> None:
    """O-MBDP's Dec-Tiger h=4 policy with seed 2 (one tree per level) is not symmetric: it
    earns 6.99599421875 when the tiger is left and 0.112420625 when it is right; half of each
    is its value, 3.554207421875."""
    model = compile_path(DOMAINS / "dectiger.mdp")
    policy = solve(model, "o-mbdp", horizon=4, max_trees=1, seed=2)
    cases = init_cases(model, ["tiger"])
    assert [(c.label, c.probability) for c in cases] == [("tiger=left", 0.5), ("tiger=right", 0.5)]
    values = [evaluate_exact(c.model, policy, horizon=4).value for c in cases]
    assert values == pytest.approx([6.99599421875, 0.112420625], abs=1e-9)
    whole = evaluate_exact(model, policy, horizon=4).value
    assert sum(c.probability * v for c, v in zip(cases, values, strict=True)) == pytest.approx(
        whole, abs=1e-9
    )
    assert whole == pytest.approx(3.554207421875, abs=1e-9)
    assert model.init[0].table == [([0], 0.5), ([1], 0.5)]  # the model itself is not changed


def test_warehouse_contents_cases() -> None:
    """The three-robot warehouse of scenario 1 draws its depot contents jointly: two cases, 1/2
    each. Each case's model fixes that draw and keeps the others (here: traction). Its
    heuristic never helps the robot at large boxes in depot 2, so that case is worth much less
    (30.1 against 10.3 on these episodes)."""
    model = compile_path(DOMAINS / "warehouse_nocomm.mdp")
    cases = init_cases(model, ["small_box", "large_box"])
    assert [c.values for c in init_cases(model, ["large_box"])] == [c.values for c in cases]  # drawn together
    assert [(c.label, c.probability) for c in cases] == [
        ("small_box=in_depot2, large_box=in_depot1", 0.5),
        ("small_box=in_depot1, large_box=in_depot2", 0.5),
    ]
    names = [v.name for v in model.variables]
    for case in cases:
        (group,) = [g for g in case.model.init if len(g.vars) == 6]
        assert len(group.table) == 1 and group.table[0][1] == 1.0
        assert {
            names[v]: model.variables[v].values[x] for v, x in zip(group.vars, group.table[0][0], strict=True)
        } == case.values
        (traction,) = [g for g in case.model.init if [names[v] for v in g.vars] == ["traction"]]
        assert traction.table == [([0], pytest.approx(0.2)), ([1], 0.8)]
    large1, large2 = cases
    r1, r2 = (simulate(c.model, heuristic_policy(model), episodes=400, seed=0) for c in cases)
    assert large1.values["large_box[1]"] == "in_depot1" and large2.values["large_box[1]"] == "in_depot2"
    assert r1.mean - r1.ci95 > r2.mean + r2.ci95 + 15


@pytest.mark.parametrize(
    ("names", "message"),
    [
        (["boxes"], "no state variable or family named 'boxes'"),
        (
            ["at[r1]", "at[r2]"],
            "at[r1], at[r2] are not drawn together at the start (separate draws: at[r1]; at[r2])",
        ),
        (
            ["at", "traction"],
            "at, traction are not drawn together at the start (separate draws: at[r1]; at[r2]; at[r3]; traction)",
        ),
    ],
)
def test_a_draw_that_is_not_there_is_an_error(names: list[str], message: str) -> None:
    model = compile_path(DOMAINS / "warehouse_localcomm.mdp")
    with pytest.raises(MacdecError, match=re.escape(message)):
        init_cases(model, names)
