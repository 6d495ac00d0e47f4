"""Every ```python block of README.md runs as written: in order, in one namespace (as the cells
of a notebook), in a fresh process whose working directory is empty."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import evoac

README = Path(__file__).resolve().parents[1] / "README.md"
SRC = Path(evoac.__file__).resolve().parents[1]

RUNNER = """
import json, sys, traceback
namespace = {"__name__": "__main__"}
for line, code in json.loads(sys.stdin.read()):
    try:
        exec(compile(code, f"README.md, block at line {line}", "exec"), namespace)
    except BaseException:
        traceback.print_exc()
        sys.exit(f"the README's python block at line {line} failed")
"""


def python_blocks(text: str) -> list[tuple[int, str]]:
    """`(line, code)` of every ```python block, the line of its opening fence 1-based."""
    return [
        (text.count("\n", 0, match.start()) + 1, match.group(1))
        for match in re.finditer(r"^```python\n(.*?)^```$", text, re.MULTILINE | re.DOTALL)
    ]


def test_python_blocks_are_found():
    blocks = python_blocks("text\n```python\na = 1\n```\n```bash\nls\n```\n```python\nb\n```\n")
    assert blocks == [(2, "a = 1\n"), (8, "b\n")]


def test_every_python_block_of_the_readme_runs_as_written(tmp_path):
    blocks = python_blocks(README.read_text())
    assert any("evoac.train(" in code for _, code in blocks)
    assert any("evoac.load_policy(" in code for _, code in blocks)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.run(
        [sys.executable, "-c", RUNNER],
        input=json.dumps(blocks),
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
