"""Throughput of the batched Monte Carlo simulator, against a plain one-episode-at-a-time loop.

    python bench/simulate.py [--agent-steps N] [--loop-agent-steps M] [--batch B] [--profile] [DOMAIN ...]

For each domain (default: the 3-robot warehouse domains/warehouse_nocomm.mdp if present, Dec-Tiger,
and the meeting grid) it runs the domain's heuristic policy with ``simulate.simulate`` (N episodes
in batches of B; N agent-steps in all, i.e. N / (horizon x agents) episodes) and with a plain Python loop that runs one episode at a time through the SAME
:class:`~macdec_dsl.engine.Engine` with batch size 1 per step, and prints agent-steps per second
(episodes x horizon x agents / wall time) of both and their ratio. Single process, single core
(numpy threads do not matter: the arrays are 1-D per variable). ``--profile`` prints the top of a
cProfile of the batched run.

Targets (DESIGN): >= 1e7 agent-steps/s on the warehouse, >= 50x the plain loop.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from macdec_dsl.engine import Engine, Sampler  # noqa: E402
from macdec_dsl.exact import option_actions, option_stops  # noqa: E402
from macdec_dsl.model import CompiledModel  # noqa: E402
from macdec_dsl.pipeline import compile_path  # noqa: E402
from macdec_dsl.policy import Policy, controllers, heuristic_policy  # noqa: E402
from macdec_dsl.simulate import simulate  # noqa: E402

DEFAULT_DOMAINS = ["warehouse_nocomm.mdp", "dectiger.mdp", "meeting_grid.mdp"]
TARGET_RATE = 1e7
TARGET_RATIO = 50.0


def plain_loop(
    model: CompiledModel, policy: Policy, episodes: int, seed: int = 0
) -> tuple[np.ndarray, float]:
    """One episode at a time, one step at a time, through the Engine with batch size 1.

    Same semantics as simulate._run_batch: per-agent asynchronous termination, the next node
    chosen from the observation at which the option terminated, options cut off at the horizon.
    Returns (the episodes' returns, seconds)."""
    engine = Engine(model)
    ctrls = controllers(policy, model)
    acts, stops = option_actions(model), option_stops(model)
    rng = np.random.default_rng(seed)
    sampler = Sampler(rng)
    n_agents, h, gamma = len(model.agents), model.horizon, model.discount
    none = np.full((1, n_agents), -1, dtype=np.int64)
    returns = np.zeros(episodes)
    start = time.perf_counter()
    for e in range(episodes):
        s = engine.sample_initial(1, rng)
        obs = [int(o) for o in engine.sample_observations(s, none, rng, initial=True)[0]]
        nodes = [int(ctrls[i].start[obs[i]]) for i in range(n_agents)]
        ret = 0.0
        for t in range(h):
            options = [int(ctrls[i].option[nodes[i]]) for i in range(n_agents)]
            a = np.array([[acts[i][options[i], obs[i]] for i in range(n_agents)]], dtype=np.int64)
            ret += gamma**t * float(engine.reward(s, a)[0])
            if t == h - 1:
                break
            _, s, _ = engine.transition(s, a, sampler)
            obs = [int(o) for o in engine.sample_observations(s, a, rng)[0]]
            for i in range(n_agents):
                if rng.random() < stops[i][options[i], obs[i]]:
                    nodes[i] = int(ctrls[i].next[nodes[i], obs[i]])
        returns[e] = ret
    return returns, time.perf_counter() - start


def bench(
    path: Path, agent_steps: int, loop_agent_steps: int, batch: int, profile: bool
) -> dict[str, object]:
    model = compile_path(path)
    policy = heuristic_policy(model)
    steps_per_episode = model.horizon * len(model.agents)
    episodes = max(2, agent_steps // steps_per_episode)
    loop_episodes = max(2, loop_agent_steps // steps_per_episode)
    simulate(model, policy, episodes=min(1000, episodes), seed=1, batch=batch)  # warm up
    if profile:
        prof = cProfile.Profile()
        prof.enable()
    res = simulate(model, policy, episodes=episodes, seed=0, batch=batch)
    if profile:
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(25)
        print(f"--- cProfile of the batched run on {path.name} (sorted by own time) ---")
        print(out.getvalue())
    batched_rate = res.agent_steps / res.seconds
    loop_returns, loop_seconds = plain_loop(model, policy, loop_episodes)
    loop_rate = loop_episodes * steps_per_episode / loop_seconds
    return {
        "domain": path.stem,
        "agents": len(model.agents),
        "horizon": model.horizon,
        "states": model.n_states,
        "episodes": episodes,
        "batched_rate": batched_rate,
        "batched_mean": res.mean,
        "batched_ci": res.ci95,
        "loop_episodes": loop_episodes,
        "loop_rate": loop_rate,
        "loop_mean": float(loop_returns.mean()),
        "loop_ci": 1.96 * float(loop_returns.std(ddof=1)) / np.sqrt(loop_episodes),
        "ratio": batched_rate / loop_rate,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "domains", nargs="*", help="domain files (default: warehouse_nocomm, dectiger, meeting_grid)"
    )
    parser.add_argument("--agent-steps", type=float, default=5e6, help="batched run size (agent-steps)")
    parser.add_argument(
        "--loop-agent-steps", type=float, default=5e3, help="plain loop run size (agent-steps)"
    )
    parser.add_argument("--batch", type=int, default=10_000, help="episodes per batch (10k is fastest here)")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args(argv)
    paths = [Path(d) for d in args.domains] or [ROOT / "domains" / d for d in DEFAULT_DOMAINS]
    rows = []
    for path in paths:
        if not path.exists():
            print(f"note: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path} is absent; skipped")
            continue
        rows.append(bench(path, int(args.agent_steps), int(args.loop_agent_steps), args.batch, args.profile))

    from rich.console import Console
    from rich.table import Table

    table = Table(title="Monte Carlo simulator throughput (heuristic policy, one core)")
    for col in (
        "domain",
        "agents",
        "h",
        "states",
        "episodes (batched / loop)",
        "batched agent-steps/s",
        "plain loop agent-steps/s",
        "ratio",
        "batched mean ± ci95",
        "loop mean ± ci95",
    ):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            str(r["domain"]),
            str(r["agents"]),
            str(r["horizon"]),
            f"{r['states']:,}",
            f"{r['episodes']:,} / {r['loop_episodes']:,}",
            f"{r['batched_rate']:.3g}",
            f"{r['loop_rate']:.3g}",
            f"{r['ratio']:.0f}x",
            f"{r['batched_mean']:.4f} ± {r['batched_ci']:.4f}",
            f"{r['loop_mean']:.4f} ± {r['loop_ci']:.4f}",
        )
    Console(width=200).print(table)
    for r in rows:
        ok_rate = r["batched_rate"] >= TARGET_RATE  # type: ignore[operator]
        ok_ratio = r["ratio"] >= TARGET_RATIO  # type: ignore[operator]
        print(
            f"{r['domain']}: rate target 1e7 {'met' if ok_rate else 'NOT met'}, "
            f"ratio target 50x {'met' if ok_ratio else 'NOT met'}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
