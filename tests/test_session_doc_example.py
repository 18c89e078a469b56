"""The worked example in docs/session-format.md writes a session that station accepts."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from station.cli import main

DOC = Path(__file__).resolve().parents[1] / "docs" / "session-format.md"


def test_doc_example_writes_a_valid_session(tmp_path: Path, capsys: object) -> None:
    code = re.search(r"## Worked example.*?```python\n(.*?)```", DOC.read_text(), re.S)
    assert code is not None, "the worked example is missing from docs/session-format.md"
    root = tmp_path / "example"
    subprocess.run([sys.executable, "-c", code.group(1), str(root)], check=True)
    assert main(["session", "validate", str(root)]) == 0
