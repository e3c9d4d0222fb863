"""write_dpomdp: :class:`FlatModel` -> ``.dpomdp`` text that reads back to identical tensors.

Numbers are written with ``repr`` (shortest text that round-trips a float64), so
``read_dpomdp(write_dpomdp(m))`` reproduces every tensor bit for bit. Per joint action, T and
O are written as a full matrix when dense and as single entries of their non-zero values when
sparse (the reader starts from zeros); R is written as ``R: ja : s : * : * : r`` lines (which
*set* R(s, ja), so their order does not matter), zeros omitted. Joint actions and joint
observations are written as per-agent indices, states as indices.

Names are written when they are valid ``.dpomdp`` identifiers and unique, otherwise they are
sanitized; items named by the reader's defaults (``s0``, ``a0``, ...) are written as counts.
"""

from __future__ import annotations

import re
from collections.abc import Callable

import numpy as np

from .flat import (
    FlatModel,
    component_table,
    default_action_names,
    default_agent_names,
    default_observation_names,
    default_state_names,
)

__all__ = ["write_dpomdp"]

_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_\-]*\Z")


def _num(x: float) -> str:
    if x == 0.0:
        return "0"
    if x == 1.0:
        return "1"
    return repr(float(x))


def _names(names: tuple[str, ...], default: Callable[[int], tuple[str, ...]]) -> str:
    """The declaration text for a list of names: a count, the names, or sanitized names."""
    if names == default(len(names)):
        return str(len(names))
    if all(_IDENT.match(n) for n in names) and len(set(names)) == len(names):
        return " ".join(names)
    clean = []
    for n in names:
        c = re.sub(r"[^A-Za-z0-9_\-]", "_", n)
        clean.append(c if c[:1].isalpha() else f"x{c}")
    if len(set(clean)) == len(clean):
        return " ".join(clean)
    return str(len(names))


def _dense(block: np.ndarray) -> bool:
    """Write a matrix block in full when at least a quarter of it is non-zero."""
    return 4 * int(np.count_nonzero(block)) >= block.size


def write_dpomdp(flat: FlatModel, comment: str | None = None) -> str:
    """The ``.dpomdp`` text of ``flat`` (see the module docstring)."""
    out: list[str] = []
    emit = out.append
    emit("# Dec-POMDP written by macdec (macdec_dsl.dpomdp.write)")
    for line in (comment or "").splitlines():
        emit(f"# {line}")
    emit(f"agents: {_names(flat.agents, default_agent_names)}")
    emit(f"discount: {_num(flat.discount)}")
    emit("values: reward")
    emit(f"states: {_names(flat.states, default_state_names)}")
    emit("start:")
    emit(" ".join(_num(x) for x in flat.b0.tolist()))
    emit("actions:")
    for acts in flat.actions:
        emit(_names(acts, default_action_names))
    emit("observations:")
    for obs in flat.observations:
        emit(_names(obs, default_observation_names))

    ja_text = [" ".join(str(c) for c in row) for row in component_table(flat.n_actions).tolist()]
    jo_text = [" ".join(str(c) for c in row) for row in component_table(flat.n_observations).tolist()]

    for ja, ja_t in enumerate(ja_text):
        block = flat.T[:, ja, :]  # (s, s')
        if _dense(block):
            emit(f"T: {ja_t} :")
            for row in block.tolist():
                emit(" ".join(_num(x) for x in row))
        else:
            ss, s2s = np.nonzero(block)
            for s, s2, p in zip(ss.tolist(), s2s.tolist(), block[ss, s2s].tolist(), strict=True):
                emit(f"T: {ja_t} : {s} : {s2} : {_num(p)}")

    for ja, ja_t in enumerate(ja_text):
        block = flat.O[ja]  # (s', jo)
        if _dense(block):
            emit(f"O: {ja_t} :")
            for row in block.tolist():
                emit(" ".join(_num(x) for x in row))
        else:
            s2s, jos = np.nonzero(block)
            for s2, jo, p in zip(s2s.tolist(), jos.tolist(), block[s2s, jos].tolist(), strict=True):
                emit(f"O: {ja_t} : {s2} : {jo_text[jo]} : {_num(p)}")

    ss, jas = np.nonzero(flat.R)
    for s, ja, r in zip(ss.tolist(), jas.tolist(), flat.R[ss, jas].tolist(), strict=True):
        emit(f"R: {ja_text[ja]} : {s} : * : * : {_num(r)}")
    emit("")
    return "\n".join(out)
