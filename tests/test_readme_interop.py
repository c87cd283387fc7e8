"""The README's interop example runs as written (with the real libraries)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

pytest.importorskip("gymnasium", reason="the gym extra is not installed")
pytest.importorskip("imitation", reason="the imitation extra is not installed")

README = Path(__file__).parent.parent / "README.md"


def _interop_example() -> str:
    text = README.read_text()
    section = text[text.index("## Interop") :]
    section = section[: section.index("\n## ", 1)]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Interop section has one Python example"
    return blocks[0]


def test_the_readme_interop_example_runs(capsys):
    namespace: dict = {"__name__": "readme_interop"}
    exec(compile(_interop_example(), str(README), "exec"), namespace)
    agreement, distance = capsys.readouterr().out.split("\n")[:2]
    assert agreement == "tensor(1.)"
    assert 0.0 <= float(distance) <= 1.0
    assert namespace["obs"] in namespace["grid_env"].observation_space
