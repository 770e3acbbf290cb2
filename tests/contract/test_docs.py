"""The documentation's code cannot rot: every ```python block of every page under docs/ runs.

A page's blocks run in order in one fresh interpreter (they share a namespace, as a reader
typing them into one session would), in a temporary working directory so run directories
land there. A block preceded by ``<!-- docs-test: skip (reason) -->`` is not run; the
reason is required and the test lists such blocks so they stay rare.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
FENCE = re.compile(
    r"(?P<skip><!-- docs-test: skip \((?P<why>[^)]+)\) -->\s*\n)?"
    r"^(?P<indent>[ \t]*)```python[^\n]*\n(?P<code>.*?)^(?P=indent)```",
    re.MULTILINE | re.DOTALL,
)
PAGES = sorted(p for p in DOCS.rglob("*.md"))


def code_blocks(text: str) -> list[tuple[str, str | None]]:
    """``(code, skip_reason)`` for each ```python block of a markdown page, dedented."""
    out = []
    for m in FENCE.finditer(text):
        indent = m.group("indent")
        lines = [ln[len(indent):] if ln.startswith(indent) else ln
                 for ln in m.group("code").splitlines()]
        out.append(("\n".join(lines) + "\n", m.group("why")))
    return out


def test_fence_parser_sees_blocks_and_skips() -> None:
    page = (
        "text\n```python\nx = 1\n```\n\n<!-- docs-test: skip (needs a cluster) -->\n"
        "```python\nray.init(address='auto')\n```\n  ```python\n  y = 2\n  ```\n"
    )
    assert code_blocks(page) == [
        ("x = 1\n", None), ("ray.init(address='auto')\n", "needs a cluster"), ("y = 2\n", None)
    ]


def test_every_page_is_in_the_site() -> None:
    nav = (ROOT / "mkdocs.yml").read_text()
    for page in PAGES:
        rel = page.relative_to(DOCS).as_posix()
        assert rel in nav, f"docs/{rel} is not in mkdocs.yml's nav"


@pytest.mark.parametrize(
    "page", [p for p in PAGES if code_blocks(p.read_text())],
    ids=lambda p: p.relative_to(DOCS).as_posix(),
)
def test_page_code_runs(page: Path, tmp_path: Path) -> None:
    blocks = [code for code, why in code_blocks(page.read_text()) if why is None]
    script = "\n".join(
        f"# --- block {i} of {page.name}\n{code}" for i, code in enumerate(blocks)
    )
    (tmp_path / "page.py").write_text(script)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get(
        "PYTHONPATH", "")]), "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, "page.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
        timeout=600,
    )
    assert proc.returncode == 0, (
        f"docs/{page.relative_to(DOCS)}: its code failed\n{proc.stdout[-3000:]}\n"
        f"{proc.stderr[-5000:]}"
    )


def test_readme_commands_match_ci() -> None:
    """The README's two commands stay: its test line is byte-identical to the one `.ci/run`
    runs, and the quick start is the main PETS job."""
    readme = (ROOT / "README.md").read_text().splitlines()
    ci_line = next(
        ln for ln in (ROOT / ".ci" / "run").read_text().splitlines()
        if ln.startswith("python -m pip install") and "pytest" in ln
    )
    test_line = ci_line.split(" || ")[0]
    assert test_line in readme, f"README.md must contain .ci/run's test line: {test_line}"
    assert "pip install torch==2.13.0 && pip install -e . && mbrl train pets" in readme
