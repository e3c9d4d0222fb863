# ruff: noqa: I001  (the command modules are imported in the order `macdec --help` lists them)
"""The ``macdec`` command line: a thin typer layer over :mod:`macdec_dsl.pipeline`.

Every command is one function registered on :data:`app` and wrapped by
:func:`~macdec_dsl.cli.common.guarded`, which turns failures into exit codes the same way for
all of them:

* 0 success; 1 bad input (a :class:`MacdecError`, rendered with file:line:col to stderr);
* 2 usage error (typer/click's own);
* 3 internal error: one short line, the traceback only with ``MACDEC_DEBUG=1``.

Each command lives in the module named after it (``check``, ``compile``, ``solve``,
``simulate``; ``codegen`` also holds ``render``, ``dpomdp`` holds ``import`` and ``export``);
:mod:`~macdec_dsl.cli.common` holds the app, the guard and what several commands share. A new
command is a function with ``@app.command(...)`` and ``@guarded`` that calls the library and
prints its result.

Every command that writes a file writes it atomically (a temporary file renamed into place), so
a failure never leaves a half-written file; with ``--json`` the result is one JSON object on
stdout, and diagnostics, notes and progress go to stderr.
"""

from __future__ import annotations

# importing a command module registers its commands; `macdec --help` lists them in this order
from . import check, compile, solve, simulate, codegen, dpomdp, format  # noqa: F401
from .common import app

__all__ = ["app"]
