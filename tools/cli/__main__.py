"""``python -m formation.tools.cli``: how the launcher starts every process of a run."""

from . import _exit_now, main

if __name__ == "__main__":  # not on a mere import (tests/test_layout.py imports every module alone)
    _exit_now(main())
