"""runtime: one object per compiled model for everything that runs it, and the one episode step.

:func:`runtime_of` returns the model's :class:`Runtime`, built once and cached by the model's
content hash (a model object seen before is found by identity, without hashing it again;
compiled models are not changed in place). It holds

* the :class:`~macdec_dsl.engine.Engine` (dynamics, observations, rewards);
* the option tables of every agent, ``(options, n_obs)``: ``acts`` (primitive action, -1
  where undefined), ``stops`` (termination probability after each observation), ``inits``
  (initiation sets), flattened for ``np.take`` by ``option * n_obs + obs``;
* the observation encoding: an agent's observation *index* is the mixed-radix number of its
  observation variables' value indices (last variable fastest); :meth:`Runtime.encode`,
  :meth:`Runtime.decode`, :meth:`Runtime.describe`, and :meth:`Runtime.decode_joint` for a
  joint observation index (agents in order, last agent fastest).

The episode step (every Monte Carlo loop of the project runs on it: the simulator, the
generated controllers' simulation, the belief-point rollouts and the reachable-error search of
``macdec check``, the Monte Carlo best responses, G-DICE's fleet):

1. :meth:`Runtime.actions`: each agent's primitive action from its option and observation;
2. :meth:`Runtime.step`: reward, sampled transition and sampled observations of a batch of
   (state, joint action) rows; a runtime model error becomes a :class:`SimulationError`
   naming the step, the state and the joint action;
3. :meth:`Runtime.ended`: which options terminate after the new observations.

A domain with ``terminal when`` has absorbing, reward-free terminal states in its IR already
(:func:`macdec_dsl.lower.make_absorbing`); :meth:`Runtime.over` says which states they are,
for the loops that report where an episode ended (the simulators).

:meth:`Runtime.episode_step` chains the three. Randomness: every draw comes from the
generator passed in, in a fixed order (transition, observations, terminations), so a seed
and a batch layout fix every episode. Terminations are drawn in one of two documented ways:
``"sparse"`` (per agent in order, a uniform only for the rows whose termination probability
lies strictly between 0 and 1: the simulator's) or ``"dense"`` (one ``(rows, agents)`` block
of uniforms, option i ends where ``u[:, i] < beta``: the rollouts').

Controllers (the simulator, G-DICE's fleet of sampled controllers): :meth:`Runtime.node_tables`
fuses the option tables with the nodes' options, so ``actions`` and ``ended`` take nodes for
options; :meth:`Runtime.controllers` adds the next nodes, for an episode step that also moves
each row's nodes on (compiled, like the model's step, when the compiled kernel is in use:
:meth:`Runtime.use_kernel`, engine/jit.py, the same values and draws as numpy). A loop over
many controllers at once whose next nodes are drawn on demand (G-DICE) is::

    rt = runtime_of(model)
    tables = rt.node_tables([table.option for table in per_agent])    # global nodes
    for t in range(horizon):
        a = rt.actions(node, obs, t, tables)                  # (rows, agents); -1 raises
        if t == horizon - 1:
            total += gamma**t * rt.reward(s, a)
            break
        r, s, obs = rt.step(s, a, rng, t)                     # rewards, next states, observations
        total += gamma**t * r
        ended = rt.ended(node, obs, rng, "sparse", tables)    # (rows, agents) bool
        ...                                                   # next nodes where ended
"""

from __future__ import annotations

import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from .engine import Engine, RuntimeModelError, describe_state, evaluate
from .errors import MacdecError
from .model import Agent, CompiledModel

if TYPE_CHECKING:
    from .engine.jit import NodeKernel

Draws = Literal["sparse", "dense"]
CACHE_SIZE = 6  # runtimes kept (by content hash)
KERNEL_ENV = "MACDEC_KERNEL"  # "1": every step of the process on the compiled kernel, "0": never
KERNEL_MIN_AGENT_STEPS = 20_000_000  # a simulation this long compiles the kernel (auto)
_by_hash: OrderedDict[str, Runtime] = OrderedDict()
_by_id: OrderedDict[int, tuple[CompiledModel, Runtime, tuple[int, float]]] = OrderedDict()


def runtime_of(model: CompiledModel) -> Runtime:
    """The runtime of ``model`` (built on first use, then cached by content hash)."""
    hit = _by_id.get(id(model))
    if hit is not None and hit[0] is model and hit[2] == _settings(model):
        _by_id.move_to_end(id(model))
        return hit[1]
    key = model.content_hash()
    rt = _by_hash.get(key)
    if rt is None:
        rt = Runtime(model, key)
        _by_hash[key] = rt
        while len(_by_hash) > CACHE_SIZE:
            _by_hash.popitem(last=False)
    else:
        _by_hash.move_to_end(key)
    _by_id[id(model)] = (model, rt, _settings(model))  # holds the model: its id is not reused while cached
    while len(_by_id) > 4 * CACHE_SIZE:
        _by_id.popitem(last=False)
    return rt


def _settings(model: CompiledModel) -> tuple[int, float]:
    """The fields a caller may change on a model in place (``model.horizon = h``): a runtime
    found by the model's id is reused only while they are what they were when it was cached
    (else it is looked up by the model's content hash again)."""
    return model.horizon, model.discount


def kernel_wanted(agent_steps: float | None = None) -> bool:
    """Whether a run of ``agent_steps`` should use the compiled kernel (engine/jit.py): always
    with ``MACDEC_KERNEL=1``, never with ``MACDEC_KERNEL=0``, else for runs of at least
    ``KERNEL_MIN_AGENT_STEPS`` (its compilation, once per model and machine, then cached, takes
    seconds to a minute). The kernel gives the values and draws of the numpy path."""
    env = os.environ.get(KERNEL_ENV, "").strip()
    if env in ("0", "1"):
        return env == "1"
    return agent_steps is not None and agent_steps >= KERNEL_MIN_AGENT_STEPS


def plan_on_kernel(model: CompiledModel, agent_steps: float = math.inf) -> bool:
    """Step a planner's simulations of ``model`` through the compiled kernel when
    :func:`kernel_wanted` says so for ``agent_steps`` (inf: a plan whose length is not known
    ahead, the staged planner's) and numba is installed. Returns whether the kernel is in use.
    A plan is minutes of simulation, so the kernel's compilation (seconds, once per model and
    machine, then cached) pays for itself; the values and draws, hence the policies, are the same."""
    return kernel_wanted(agent_steps) and runtime_of(model).use_kernel()


def clear_cache() -> None:
    """Forget every cached runtime (tests; a process that frees memory)."""
    _by_hash.clear()
    _by_id.clear()


class SimulationError(MacdecError):
    """A runtime model error (``error``: a conflict, a value out of its domain, probabilities
    not summing to 1) met at step ``t`` of an episode, in the state and with the joint action
    described by ``state`` and ``actions``."""

    def __init__(self, error: RuntimeModelError, t: int, state: str, actions: str) -> None:
        self.error, self.t, self.state, self.actions = error, t, state, actions
        super().__init__(f"at t={t}, in state ({state}) with actions ({actions}): {error.detail}")


def runtime_failure(
    model: CompiledModel, exc: RuntimeModelError, t: int, s: np.ndarray, a: np.ndarray
) -> SimulationError:
    """The :class:`SimulationError` for ``exc``, raised by the step from states ``s`` with
    joint actions ``a`` (rows x agents) at step ``t``: the witness is the failing row."""
    row = min(exc.row, s.shape[0] - 1)
    acts = ", ".join(f"{ag.name}:{ag.actions[int(a[row, i])]}" for i, ag in enumerate(model.agents))
    return SimulationError(exc, t, describe_state(model, s[row]), acts)


# ---- observation encoding (needs the agent only) ---------------------------------------------


def obs_values(agent: Agent, index: int) -> tuple[int, ...]:
    """The value index of each of ``agent``'s observation variables in observation ``index``."""
    out: list[int] = []
    for var in reversed(agent.observations):
        n = len(var.values)
        out.append(index % n)
        index //= n
    return tuple(reversed(out))


def obs_index(agent: Agent, values: Any) -> int:
    """The observation index of value indices ``values`` (one per observation variable)."""
    index = 0
    for var, v in zip(agent.observations, values, strict=True):
        index = index * len(var.values) + int(v)
    return index


def obs_labels(agent: Agent, index: int) -> tuple[str, ...]:
    """The value names of observation ``index`` (one per observation variable)."""
    return tuple(var.values[v] for var, v in zip(agent.observations, obs_values(agent, index), strict=True))


def obs_text(agent: Agent, index: int) -> str:
    """``(var=value, ...)``: observation ``index`` as text."""
    names = obs_labels(agent, index)
    return "(" + ", ".join(f"{v.name}={x}" for v, x in zip(agent.observations, names, strict=True)) + ")"


def decode_joint(jo: np.ndarray, n_obs: list[int]) -> np.ndarray:
    """Joint observation index -> per-agent observation index (rows, agents), last agent fastest."""
    out = np.zeros((jo.shape[0], len(n_obs)), dtype=np.int64)
    rest = jo.copy()
    for i in range(len(n_obs) - 1, -1, -1):
        out[:, i] = rest % n_obs[i]
        rest //= n_obs[i]
    return out


@dataclass(frozen=True)
class Tables:
    """Per agent, flat tables indexed by ``k * n_obs + o``: ``acts`` (primitive action, -1
    where undefined) and ``stops`` (termination probability after observation o), where k is
    an option (:attr:`Runtime.tables`) or a controller node running an option
    (:meth:`Runtime.node_tables`: the option tables fused with the nodes' options, so a step
    looks a node's action up in one gather). ``random_stop[i]``: some stop of agent i lies
    strictly between 0 and 1 (else terminations need no draw)."""

    acts: list[np.ndarray]
    stops: list[np.ndarray]
    random_stop: list[bool]


@dataclass
class Step:
    """One episode step of a batch: the joint actions taken, the rewards, the next states and
    observations (the inputs at the horizon's last step), and which agents' options ended
    (None at the last step)."""

    a: np.ndarray
    reward: np.ndarray
    s: np.ndarray
    obs: np.ndarray
    ended: np.ndarray | None


class Runtime:
    """What running one compiled model needs (see the module docstring)."""

    def __init__(self, model: CompiledModel, key: str | None = None) -> None:
        self.model = model
        self.key = model.content_hash() if key is None else key
        self.engine = Engine(model)
        self.agents = model.agents
        self.n_agents = len(model.agents)
        self.n_obs = [a.n_obs for a in model.agents]
        self.acts = [
            np.array([o.action for o in a.options], dtype=np.int64).reshape(len(a.options), a.n_obs)
            for a in model.agents
        ]
        self.stops = [
            np.array([o.stop for o in a.options], dtype=float).reshape(len(a.options), a.n_obs)
            for a in model.agents
        ]
        self.inits = [
            np.array([o.init for o in a.options], dtype=bool).reshape(len(a.options), a.n_obs)
            for a in model.agents
        ]
        for table in (*self.acts, *self.stops, *self.inits):
            table.flags.writeable = False  # shared by every user of the model
        self.tables = Tables(
            [x.ravel() for x in self.acts],
            [x.ravel() for x in self.stops],
            [bool(((x > 0) & (x < 1)).any()) for x in self.stops],
        )
        if kernel_wanted():
            self.use_kernel()

    def use_kernel(self, on: bool = True) -> bool:
        """Step through the compiled kernel (``on``; built on first use; None without numba or
        for a model it does not cover) or numpy only. Returns whether the kernel is in use.
        Either way every value and draw is the same."""
        return self.engine.use_kernel(on)

    def node_tables(self, options: list[np.ndarray]) -> Tables:
        """The option tables fused with controllers: ``options[i][g]`` is the option agent i's
        node g runs; entry ``g * n_obs + o`` is that option's under observation o."""
        acts = [self.acts[i][np.asarray(opt, dtype=np.int64)].ravel() for i, opt in enumerate(options)]
        stops = [self.stops[i][np.asarray(opt, dtype=np.int64)].ravel() for i, opt in enumerate(options)]
        return Tables(acts, stops, [bool(((x > 0) & (x < 1)).any()) for x in stops])

    def controllers(self, options: list[np.ndarray], nexts: list[np.ndarray]) -> Controllers:
        """Controllers for :meth:`episode_step`: ``options[i][g]`` is the option agent i's node
        g runs, ``nexts[i][g, o]`` the node entered when it ends under observation o (-1: the
        policy ends there)."""
        return Controllers(self, options, nexts)

    # ---- observation encoding
    def encode(self, agent: int, values: Any) -> int:
        return obs_index(self.agents[agent], values)

    def decode(self, agent: int, index: int) -> tuple[int, ...]:
        return obs_values(self.agents[agent], index)

    def describe(self, agent: int, index: int) -> str:
        return obs_text(self.agents[agent], index)

    def decode_joint(self, jo: np.ndarray) -> np.ndarray:
        return decode_joint(jo, self.n_obs)

    # ---- episodes
    def initial(self, rows: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``rows`` initial states and their initial observations (rows, agents)."""
        s = self.engine.sample_initial(rows, rng)
        none = np.full((rows, self.n_agents), -1, dtype=np.int64)
        return s, self.engine.sample_observations(s, none, rng, initial=True)

    def keys(self, index: np.ndarray, obs: np.ndarray) -> list[np.ndarray]:
        """Per agent, the table entries ``index[:, i] * n_obs + obs[:, i]`` of (rows, agents)
        options or nodes and observations."""
        return [index[:, i] * n + obs[:, i] for i, n in enumerate(self.n_obs)]

    def actions(
        self,
        options: np.ndarray,
        obs: np.ndarray,
        t: int | None = None,
        tables: Tables | None = None,
        keys: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """Primitive action (rows, agents) of each agent's option (or node, with node
        ``tables``) under its observation; with ``t``, an undefined action (-1) raises
        MacdecError naming the agent and the step. ``keys``: :meth:`keys`, when made."""
        tab = self.tables if tables is None else tables
        keys = self.keys(options, obs) if keys is None else keys
        a = np.empty((options.shape[0], self.n_agents), dtype=np.int64, order="F")
        for i in range(self.n_agents):
            tab.acts[i].take(keys[i], out=a[:, i])
        if t is not None and (a < 0).any():
            i = int(np.flatnonzero((a < 0).any(axis=0))[0])
            raise MacdecError(f"an option of agent {self.agents[i].name} has no action at t={t}")
        return a

    def over(self, s: np.ndarray) -> np.ndarray | None:
        """Which of the states ``s`` (rows, variables) are terminal, where the episode is over
        (the domain's ``terminal when``; bool per row), or None for a model without one. The
        model's IR already makes them absorbing and reward-free: this only tells where."""
        end = self.model.terminal_state
        if end is None:
            return None
        env = {"s": np.asarray(s, dtype=np.int64), "tables": self.model.tables}
        return np.broadcast_to(np.asarray(evaluate(end.cond, env), dtype=bool), (s.shape[0],)).copy()

    def reward(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Rewards of (state, joint action) rows."""
        return self.engine.reward(s, a)

    def step(
        self,
        s: np.ndarray,
        a: np.ndarray,
        rng: np.random.Generator,
        t: int | None = 0,
        reward: bool = True,
    ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """The environment step of a batch: ``(rewards, next states, observations)`` for states
        ``s`` (rows, variables) and joint actions ``a`` (rows, agents). Draws the transition,
        then the observations, from ``rng``. A runtime model error raises
        :class:`SimulationError` at step ``t`` (with ``t`` None, the engine's error as it is).
        ``reward=False`` skips the rewards (None)."""
        try:
            return self.engine.sample_step(s, a, rng, reward)
        except RuntimeModelError as exc:
            if t is None:
                raise
            raise runtime_failure(self.model, exc, t, s, a) from None

    def ended(
        self,
        options: np.ndarray,
        obs: np.ndarray,
        rng: np.random.Generator,
        draws: Draws = "sparse",
        tables: Tables | None = None,
        keys: list[np.ndarray] | None = None,
    ) -> np.ndarray:
        """Which options terminate (rows, agents) after observations ``obs``: agent i's option
        (or node, with node ``tables``) k ends with probability ``stops[i][k * n_obs + o]``,
        drawn as ``draws`` says (module docstring). ``keys``: :meth:`keys`, when made."""
        tab = self.tables if tables is None else tables
        keys = self.keys(options, obs) if keys is None else keys
        rows = options.shape[0]
        if draws == "dense":
            u = rng.random((rows, self.n_agents))
            out = np.empty((rows, self.n_agents), dtype=bool)
            for i in range(self.n_agents):
                out[:, i] = u[:, i] < tab.stops[i].take(keys[i])
            return out
        out = np.empty((rows, self.n_agents), dtype=bool, order="F")
        for i in range(self.n_agents):
            beta = tab.stops[i].take(keys[i])
            term = beta >= 1.0
            if tab.random_stop[i]:
                unsure = np.flatnonzero((beta > 0.0) & (beta < 1.0))
                if unsure.size:
                    term[unsure] = rng.random(unsure.size) < beta[unsure]
            out[:, i] = term
        return out

    def episode_step(
        self,
        s: np.ndarray,
        options: np.ndarray,
        obs: np.ndarray,
        rng: np.random.Generator,
        t: int | None,
        last: bool = False,
        draws: Draws = "sparse",
        tables: Tables | None = None,
        controllers: Controllers | None = None,
    ) -> Step:
        """Actions, reward, transition, observations and terminations of one step (module
        docstring) for each row's options (or nodes, with node ``tables``); at the ``last``
        step only the actions and the reward. With ``controllers`` (:meth:`controllers`)
        ``options`` holds each row's nodes, which move on in place where options end
        ("sparse" draws), and a policy ending before the horizon raises MacdecError; with the
        compiled kernel in use its actions and terminations are compiled too."""
        fast = None if controllers is None else controllers.fast
        if fast is not None:
            a, bad = fast.actions(options, obs)
            if bad >= 0:
                raise MacdecError(f"an option of agent {self.agents[bad].name} has no action at t={t}")
        else:
            a = self.actions(options, obs, t, tables if controllers is None else controllers.tables)
        if last:
            return Step(a, self.engine.reward(s, a), s, obs, None)
        r, s_next, obs_next = self.step(s, a, rng, t)
        assert r is not None
        if controllers is None:
            return Step(a, r, s_next, obs_next, self.ended(options, obs_next, rng, draws, tables))
        if fast is not None:
            ended = np.empty(options.shape, dtype=bool, order="F")
            bad = fast.advance(options, obs_next, rng, ended)
        else:
            ended = self.ended(options, obs_next, rng, "sparse", controllers.tables)
            bad = controllers.move(options, obs_next, ended)
        if bad >= 0:
            raise MacdecError(
                f"the policy of agent {self.agents[bad].name} ends before the horizon (at t={0 if t is None else t + 1})"
            )
        return Step(a, r, s_next, obs_next, ended)


class Controllers:
    """Controllers for :meth:`Runtime.episode_step` (from :meth:`Runtime.controllers`): the
    option tables fused with the nodes (``tables``), the next node of every (node,
    observation) flattened (``nexts``), and their compiled form when the runtime's compiled
    kernel is in use (``fast``, engine/jit.py's NodeKernel; else None)."""

    def __init__(self, rt: Runtime, options: list[np.ndarray], nexts: list[np.ndarray]) -> None:
        self.n_obs = rt.n_obs
        self.tables = rt.node_tables(options)
        self.nexts = [np.ascontiguousarray(x).reshape(-1) for x in nexts]
        self.fast: NodeKernel | None = None
        if rt.engine.kernel is not None:
            from .engine.jit import NodeKernel

            try:
                self.fast = NodeKernel(self.tables.acts, self.tables.stops, self.nexts, self.n_obs)
            except Exception:  # noqa: BLE001 - no compiled node tables: the numpy path
                self.fast = None

    def move(self, nodes: np.ndarray, obs: np.ndarray, ended: np.ndarray) -> int:
        """Move every ended option's node (in place) to its next node; -1, or the first agent
        whose policy ends there (its nodes then unchanged)."""
        for i, n in enumerate(self.n_obs):
            rows = np.flatnonzero(ended[:, i])
            if rows.size:
                nxt = self.nexts[i].take(nodes[rows, i] * n + obs[rows, i])
                if (nxt < 0).any():
                    return i
                nodes[rows, i] = nxt
        return -1
