"""The ``formation`` command line and what it runs: ``cli/``, ``launch/`` (orchestration), ``logs/``,
``foxglove/``, ``sweeps/`` and ``bench/``, with the in-process run (``sim``) and tables at the top."""
