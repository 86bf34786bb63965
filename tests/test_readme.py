"""The README's quick start runs as written and shows what it says it shows."""

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _block(after_heading: str) -> str:
    text = README.read_text()
    section = text[text.index(after_heading):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_quick_start_runs_and_separates_trained_from_far_states():
    code = _block("## Quick start")
    assert len(code.strip().splitlines()) <= 20
    torch.manual_seed(0)
    ns: dict = {}
    exec(compile(code, "README quick start", "exec"), ns)
    rel = ns["out"].reliability["both"]
    assert float(rel[0]) > 0.5 and float(rel[1]) < 0.1
