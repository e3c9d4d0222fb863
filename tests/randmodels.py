"""A hypothesis strategy for small random MacDec-POMDP models, written as language TEXT.

Each model has 2 agents, 1-2 state variables with 2-3 values, 2 primitive actions per agent
(stochastic, guarded and distribution effects; an optional joint rule that overrides them),
one noisy observation variable per agent (optionally a noisy or constant initial observation),
1-3 multi-step options per agent with start conditions, policies over the observation and
probabilistic stop conditions (``stop when o == x with 0.6;``), sometimes a primitive option,
sometimes no options at all (every primitive action then is a one-step option), and random
reward terms (constant-guarded, ``match`` over the joint action, ``does``).

Write conflicts cannot occur by construction: each state variable is written by the actions
of one agent only, and by at most one rule (a rule's write overrides the actions' writes).
Every agent has at least one option without a start condition, so a legal policy of any depth
exists. Probabilities are hundredths, so constant distributions sum to 1 exactly enough.
"""

from __future__ import annotations

from dataclasses import dataclass

from hypothesis import strategies as st


@dataclass(frozen=True)
class RandomModel:
    text: str
    horizon: int

    def __repr__(self) -> str:  # hypothesis prints the falsifying example: show the program
        return f"RandomModel(horizon={self.horizon}, text=\n{self.text})"


def _num(draw: st.DrawFn) -> str:
    return str(draw(st.sampled_from([-5, -3, -2, -1, -0.5, 0, 0.5, 1, 2, 3, 4, 7])))


def _dist(draw: st.DrawFn, values: list[str], allow_point: bool = True) -> str:
    """A distribution over ``values`` as text: a point, ``uniform`` or ``{v: p, ...}``."""
    kind = draw(st.sampled_from(["table", "table", "uniform"] + (["point"] if allow_point else [])))
    if kind == "point":
        return draw(st.sampled_from(values))
    if kind == "uniform":
        return "uniform"
    weights = draw(st.lists(st.integers(0, 10), min_size=len(values), max_size=len(values)))
    if sum(weights) == 0:
        weights[0] = 1
    total = sum(weights)
    cents = [w * 100 // total for w in weights]
    cents[-1] += 100 - sum(cents)
    return "{" + ", ".join(f"{v}: {c / 100:.2f}" for v, c in zip(values, cents, strict=True)) + "}"


def _prob(draw: st.DrawFn) -> str:
    return draw(st.sampled_from(["0.1", "0.3", "0.5", "0.6", "0.75", "0.9"]))


@st.composite
def random_models(draw: st.DrawFn) -> RandomModel:
    horizon = draw(st.integers(2, 4))
    discount = draw(st.sampled_from(["1.0", "0.9"]))
    n_vars = draw(st.integers(1, 2))
    var_values = [[f"s{k}v{j}" for j in range(draw(st.integers(2, 3)))] for k in range(n_vars)]
    agents = ["a1", "a2"]
    out = [f"domain rand;\nhorizon {horizon};\ndiscount {discount};\nagents a1, a2;\n"]
    for k, vals in enumerate(var_values):
        out.append(f"type S{k} = {{{', '.join(vals)}}};\nstate x{k} : S{k};\n")
        init = draw(st.sampled_from(["point", "uniform", "table"]))
        if init == "point":
            out.append(f"init x{k} = {draw(st.sampled_from(vals))};\n")
        elif init == "uniform":
            out.append(f"init x{k} ~ uniform;\n")
        else:
            out.append(f"init x{k} ~ {_dist(draw, vals, allow_point=False)};\n")

    def cond_on_state() -> str:
        k = draw(st.integers(0, n_vars - 1))
        op = draw(st.sampled_from(["==", "!="]))
        return f"x{k} {op} {draw(st.sampled_from(var_values[k]))}"

    def effect(k: int, i: int) -> str:
        """One effect chain on variable x{k} (owned by agent i)."""
        vals = var_values[k]
        kind = draw(st.sampled_from(["assign", "dist", "guarded", "branches", "does"]))
        if kind == "assign":
            return f"x{k} := {draw(st.sampled_from(vals))};"
        if kind == "dist":
            return f"x{k} := {_dist(draw, vals)};"
        if kind == "branches":
            p = draw(st.integers(1, 99))
            return f"{{ {p / 100:.2f} -> x{k} := {draw(st.sampled_from(vals))}; {(100 - p) / 100:.2f} -> skip; }}"
        guard = cond_on_state()
        if kind == "does":
            other = agents[1 - i]
            guard = f"does({other}, {draw(st.sampled_from(['p', 'q']))}{2 - i}) and {guard}"
        p = draw(st.integers(1, 99))
        return (
            f"when {guard} {{ {p / 100:.2f} -> x{k} := {draw(st.sampled_from(vals))}; "
            f"{(100 - p) / 100:.2f} -> skip; }} else -> x{k} := {_dist(draw, vals)};"
        )

    owner = [k % 2 for k in range(n_vars)]  # x0 by a1, x1 by a2
    for i, agent in enumerate(agents):
        mine = [k for k in range(n_vars) if owner[k] == i]
        for act in ("p", "q"):
            effects = [effect(k, i) for k in mine if draw(st.booleans())]
            body = " ".join(effects)
            out.append(f"action {act}{i + 1} for {agent} {{ {body} }}\n")
    if draw(st.booleans()):
        k = draw(st.integers(0, n_vars - 1))
        out.append(
            f"rule r {{ when does(a1, {draw(st.sampled_from(['p1', 'q1']))}) and "
            f"does(a2, {draw(st.sampled_from(['p2', 'q2']))}) -> x{k} := {_dist(draw, var_values[k])}; }}\n"
        )

    obs_values = []
    for i, agent in enumerate(agents):
        n = i + 1
        vals = [f"o{n}{c}" for c in "abc"[: draw(st.integers(2, 3))]]
        obs_values.append(vals)
        out.append(f"type O{n} = {{{', '.join(vals)}}};\n")
        cases = []
        initially = draw(st.sampled_from(["none", "point", "dist"]))
        if initially == "point":
            cases.append(f"initially -> {draw(st.sampled_from(vals))};")
        elif initially == "dist":
            cases.append(f"initially -> {_dist(draw, vals, allow_point=False)};")
        k = draw(st.integers(0, n_vars - 1))
        for v in draw(
            st.lists(st.sampled_from(var_values[k]), min_size=1, max_size=len(var_values[k]), unique=True)
        ):
            guard = f"x{k} == {v}"
            if draw(st.integers(0, 3)) == 0:
                guard = f"does({agent}, p{n}) and {guard}"
            cases.append(f"when {guard} -> {_dist(draw, vals)};")
        cases.append(f"else -> {_dist(draw, vals)};")
        out.append(f"observe z{n} : O{n} for {agent} {{ {' '.join(cases)} }}\n")

    for t in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["state", "match", "does"]))
        if kind == "state":
            out.append(f"reward r{t}: {_num(draw)} when {cond_on_state()};\n")
        elif kind == "does":
            n = draw(st.integers(1, 2))
            out.append(
                f"reward r{t}: {_num(draw)} when does(a{n}, {draw(st.sampled_from(['p', 'q']))}{n}) "
                f"and {cond_on_state()};\n"
            )
        else:
            out.append(
                f"reward r{t}: match (a1, a2) {{ (p1, p2) -> {_num(draw)}, "
                f"(q1, _) -> if {cond_on_state()} then {_num(draw)} else {_num(draw)}, "
                f"else -> {_num(draw)} }};\n"
            )

    for i, agent in enumerate(agents):
        n = i + 1
        vals = obs_values[i]
        kind = draw(st.sampled_from(["options", "options", "options", "none"]))
        if kind == "none":
            continue  # every primitive action is a one-step option
        n_opt = draw(st.integers(1, 3))
        for j in range(n_opt):
            lines = []
            if j > 0 and draw(st.booleans()):  # option 0 is always legal: a policy always exists
                for v in draw(
                    st.lists(st.sampled_from(vals), min_size=1, max_size=len(vals) - 1, unique=True)
                ):
                    lines.append(f"start when z{n} == {v};")
            a, b = draw(st.permutations([f"p{n}", f"q{n}"]))
            lines.append(f"policy {{ when z{n} == {draw(st.sampled_from(vals))} -> {a}; else -> {b}; }}")
            stops = draw(st.lists(st.sampled_from(vals), min_size=1, max_size=len(vals), unique=True))
            for v in stops:
                p = draw(st.sampled_from(["", " with 0.6", " with 0.3", " with 0.85"]))
                lines.append(f"stop when z{n} == {v}{p};")
            if draw(st.integers(0, 3)) == 0:
                lines.append(f"stop when true with {_prob(draw)};")
            out.append(f"option m{n}_{j} for {agent} {{ {' '.join(lines)} }}\n")
        if draw(st.integers(0, 3)) == 0:
            out.append(f"option {draw(st.sampled_from(['p', 'q']))}{n} for {agent};\n")
    return RandomModel(text="".join(out), horizon=horizon)
