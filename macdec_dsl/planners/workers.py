"""Independent planner jobs, deterministic whatever runs them: :func:`run_jobs` of
:mod:`macdec_dsl.backend` (in-process, local worker processes or Ray).

Invariant: job j is called with its own generator, seeded by ``(*key, j)``, so results
depend on the key and the jobs, never on the backend or how many workers ran them.
"""

from __future__ import annotations

from ..backend import Job, run_jobs

__all__ = ["Job", "run_jobs"]
