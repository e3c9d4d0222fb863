"""Locate the data folders (``grammar/``, ``codegen/``) in a wheel or in a checkout.

The wheel carries them inside the package (``macdec_dsl/grammar``); a checkout or an
editable install has them beside the package, at the top of the repository.
"""

from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent


def data_dir(name: str) -> Path:
    for candidate in (_PACKAGE / name, _PACKAGE.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"macdec installation is missing its {name}/ folder")


def grammar_path() -> Path:
    return data_dir("grammar") / "macdec.lark"


def templates_dir() -> Path:
    return data_dir("codegen")
