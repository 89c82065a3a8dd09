"""A bounded coverage-guided fuzz run (atheris) of the decoders: no input may crash them."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

FUZZER = Path(__file__).parent / "fuzz" / "fuzz_decoders.py"
SECONDS = int(os.environ.get("FORMATION_FUZZ_SECONDS", "20"))


def test_decoders_survive_a_fuzz_run(tmp_path: Path) -> None:
    pytest.importorskip("atheris", reason="atheris (coverage-guided fuzzer) is not installed")
    (tmp_path / "corpus").mkdir()
    proc = subprocess.run([sys.executable, str(FUZZER), f"-max_total_time={SECONDS}", "-rss_limit_mb=1024",
                           str(tmp_path / "corpus")], cwd=tmp_path, capture_output=True, text=True,
                          timeout=SECONDS + 120)
    crashes = list(tmp_path.glob("crash-*")) + list(tmp_path.glob("leak-*")) + list(tmp_path.glob("oom-*"))
    assert proc.returncode == 0 and not crashes, proc.stderr[-3000:]
    runs = re.search(r"Done (\d+) runs", proc.stderr)
    assert runs and int(runs.group(1)) > 1000, proc.stderr[-2000:]
    print(f"fuzz: {runs.group(1)} inputs in {SECONDS} s, no crash")
