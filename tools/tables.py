"""Tables for the terminal: rich's ``Table`` whose columns fold a long value onto more lines instead of cutting it.

A piped command's console is 80 columns wide, and rich's default is to cut what does not
fit with an ellipsis: ``local_mi…`` for ``local_minimum``. Every table of the command line
is made from this one, so nothing shown is ever cut.
"""

from __future__ import annotations

from typing import Any

from rich import table as _rich


class Table(_rich.Table):
    """A rich table whose columns default to ``overflow="fold"``."""

    def add_column(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("overflow", "fold")
        super().add_column(*args, **kwargs)
