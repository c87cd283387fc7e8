"""The settings every fuzz test (``tests/test_fuzz_*.py``) runs under, and their contract.

Each fuzz test is parametrized over ``SCALES``: the default run draws a bounded,
reproducible sample (``derandomize``: the same examples on every machine and every run,
no example database), and ``-m slow`` draws ``SLOW_FACTOR`` times as many. A fixed
per-example deadline turns a hang into a failure rather than a stuck CI job.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable
from datetime import timedelta

import pytest
from hypothesis import HealthCheck, settings

__all__ = [
    "DEADLINE",
    "SCALES",
    "SLOW_FACTOR",
    "assert_one_line",
    "fuzz",
    "run_cli",
]

SLOW_FACTOR = 20
# Generous for a shared 2-core machine; the slowest example (a tiny fit) takes ~0.1 s.
DEADLINE = timedelta(seconds=10)

SCALES = pytest.mark.parametrize(
    "scale",
    [pytest.param(1, id="default"), pytest.param(SLOW_FACTOR, id="slow", marks=pytest.mark.slow)],
)


def fuzz(max_examples: int, scale: int, deadline: timedelta | None = DEADLINE) -> settings:
    """Hypothesis settings for ``max_examples * scale`` derandomized examples (``deadline``
    None: no per-example deadline)."""
    return settings(
        max_examples=max_examples * scale,
        derandomize=True,
        database=None,
        deadline=deadline,
        # File-writing examples are slower than Hypothesis expects of a generator.
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        print_blob=False,
    )


def assert_one_line(message: str, *parts: str) -> None:
    """``message`` is a single non-empty line that contains every one of ``parts``."""
    assert message.strip(), "empty message"
    assert "\n" not in message.strip(), f"not one line: {message!r}"
    for part in parts:
        assert part in message, f"{part!r} not in {message!r}"


def run_cli(main: Callable[[list[str]], int], argv: list[str]) -> tuple[int, str]:
    """``main(argv)`` with stderr captured: ``(exit status, stderr)``; a ``SystemExit``
    (argparse's errors) counts as its status."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
    return code, err.getvalue()


@SCALES
def test_fuzz_settings_are_reproducible_and_bounded(scale: int) -> None:
    s = fuzz(10, scale)
    assert s.derandomize and s.database is None and s.deadline == DEADLINE
    assert s.max_examples == 10 * scale
