"""docs/guides/own-loop.md runs as it is written: its ```python blocks, in order, in one
namespace, and its loop learns (checked here against the chance level, not against a
number the guide prints)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "guides" / "own-loop.md"


def python_blocks(markdown: str) -> list[str]:
    """The bodies of the ```python fences, in order."""
    return re.findall(r"^```python\n(.*?)^```$", markdown, flags=re.S | re.M)


def test_the_guide_has_its_blocks():
    blocks = python_blocks(GUIDE.read_text())
    # A fence renamed or broken would silently drop a block from the run below.
    assert len(blocks) == GUIDE.read_text().count("```python") == 5
    assert any("for step in range(100):" in b for b in blocks)


def test_the_guides_code_runs_in_order_and_its_loop_learns(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the guide saves its weights into the working folder
    namespace: dict = {"__name__": "own_loop_guide"}
    start = time.process_time()
    for i, block in enumerate(python_blocks(GUIDE.read_text())):
        exec(compile(block, f"{GUIDE.name} block {i + 1}", "exec"), namespace)
    seconds = time.process_time() - start
    losses, error = namespace["losses"], namespace["error"]
    assert len(losses) == 100
    # Two classes about equally often: a network that learned nothing stays near ln 2 and
    # errs near 50%; after 100 steps of batch 64 the loss is down by more than a tenth and
    # the error on 1,000 new examples well under 50% (seed-fixed; measured 0.70 -> 0.56
    # and 27% on one CPU thread).
    assert abs(np.mean(losses[:10]) - np.log(2)) < 0.05
    assert np.mean(losses[-10:]) < 0.9 * np.mean(losses[:10])
    assert error < 0.36
    assert "loss " in capsys.readouterr().out
    assert (tmp_path / "mixin-2d-block.pt").is_file()
    print(f"own-loop guide: {seconds:.1f} s of CPU")  # shown with -s; speed is never asserted
