"""Optional dependencies: the one place that imports a library of a pip extra.

Each adapter (``vrirl.interop``, ``vrirl fit --gym``, ``vrirl bench``'s peers) asks for
the library it needs when it is called, so importing vrirl costs nothing and a user
without the extra gets a one-line error that names it (as stable-baselines3 does for its
optional dependencies).
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType

__all__ = ["EXTRAS", "require"]

# The pip extra of vrirl that installs each library (pyproject.toml's optional-dependencies).
EXTRAS: dict[str, str] = {
    "gymnasium": "gym",
    "seals": "seals",
    "imitation": "imitation",
    "stable_baselines3": "imitation",
    "minari": "minari",
    "h5py": "minari",
}


def require(module: str, what: str, extra: str | None = None) -> ModuleType:
    """Import ``module`` (e.g. ``"gymnasium.spaces"``) for ``what`` (the caller's name).

    ``extra`` names the pip extra in the error where the caller's is not the library's
    own (``vrirl bench``'s peers: ``"peers"``); None looks it up in ``EXTRAS``.

    Raises:
        ImportError: when the library is not installed, in one line naming the extra,
            e.g. ``from_gymnasium needs gymnasium: pip install "vrirl[gym]"``. A library
            that is installed but fails to import (a dependency of its own, a module its
            version lacks) raises its own error unchanged.
    """
    root = module.split(".", 1)[0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != root and importlib.util.find_spec(root) is not None:
            raise  # the library is there; a module of it, or one it needs, is not
        extra = extra or EXTRAS.get(root, "interop")
        raise ImportError(f'{what} needs {root}: pip install "vrirl[{extra}]"') from None
