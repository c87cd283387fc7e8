"""``python -m vrirl.cli``: the same as the ``vrirl`` console script."""

from vrirl.cli import console

console()
