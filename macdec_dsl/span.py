"""Source positions shared by every stage that reports on the user's text."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Span(BaseModel):
    """A region of one source file: 1-based line/column, 0-based character offsets.

    ``end_column`` is exclusive, as in lark's ``meta``.
    """

    model_config = ConfigDict(frozen=True)

    file: str
    line: int
    column: int
    end_line: int
    end_column: int
    start: int
    end: int

    def label(self) -> str:
        return f"{self.file}:{self.line}:{self.column}"
