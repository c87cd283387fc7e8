"""Built-in environments."""

from vrirl.envs.grid import ObjectGrid

__all__ = ["ObjectGrid"]
