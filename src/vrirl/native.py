"""The optional compiled kernels of the fused likelihood (eq. 11) and Q's forward pass, opt-in.

With the environment variable ``VRIRL_NATIVE=1`` the tanh network's tile loops on the
factored path run in C++ (``csrc/online_nll.cpp``), with no Python between the ops and the
frames' shares on threads of their own without the GIL:

- the online path of ``factored_nll`` (``vrirl.factored._online_tanh_nll``: 10^4 actions,
  a frame's actions in several tiles): the same tiles, tanh layers, online softmax and
  taken pairs' term;
- ``factored_nll`` where a frame's actions fit one tile (256 actions, ``vrirl jigsaws
  evaluate``; eager: ``_kept_tanh_nll``): blocks of whole frames, each backpropagated at
  once from its exact softmax;
- Q's forward pass without a gradient (``factored_q``: scoring, learning curves).

They are compiled on first use with ``torch.utils.cpp_extension`` (a C++ compiler and
ninja needed; about a minute once, cached in ``TORCH_EXTENSIONS_DIR`` afterwards). Where
they cannot be built, a warning says why, once, and the eager path runs; the eager path is
the reference either way.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import os
import platform
import warnings
from pathlib import Path
from typing import Any

ENV = "VRIRL_NATIVE"
SOURCE = Path(__file__).parent / "csrc" / "online_nll.cpp"


def enabled() -> bool:
    """Whether ``VRIRL_NATIVE`` asks for the compiled kernel (``1``, ``true``, ``yes``)."""
    return os.environ.get(ENV, "").strip().lower() in ("1", "true", "yes", "on")


def _cpu_tag() -> str:
    """A short hash of this CPU's model and flags: the build uses ``-march=native``, so a
    cached build is only reused on the kind of CPU it was compiled for."""
    text = platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                text += line
                if line.startswith("flags"):
                    break
    except OSError:
        pass
    return hashlib.sha1(text.encode()).hexdigest()[:10]


@functools.cache
def build() -> tuple[Any | None, str]:
    """Compile (or load the cached build of) the kernel -> ``(module, "")``, or
    ``(None, why)`` where it cannot be built. Built once per process."""
    try:
        # Imported only when asked for: it brings setuptools along.
        cpp_extension = importlib.import_module("torch.utils.cpp_extension")
        module = cpp_extension.load_inline(
            name=f"vrirl_online_nll_{_cpu_tag()}",
            cpp_sources=SOURCE.read_text(),
            # -fno-trapping-math, as torch's own build: without it the compiler keeps the
            # comparisons of tanh's clamp as branches (an ordered compare may raise an FP
            # exception), and a loop of tanh does not vectorise where no AVX-512 path is
            # written by hand (AVX2: the share's tanh ran one float at a time).
            extra_cflags=[
                "-O3",
                "-march=native",
                "-mprefer-vector-width=512",
                "-fno-trapping-math",
            ],
            verbose=False,
        )
    except Exception as exc:  # a missing compiler, ninja, headers: fall back, say why
        return None, f"{type(exc).__name__}: {str(exc).strip().splitlines()[-1][:300]}"
    return module, ""


@functools.cache
def _warn_once(why: str) -> None:
    warnings.warn(
        f"{ENV}=1 but the compiled kernel could not be built ({why}); using the eager path",
        RuntimeWarning,
        stacklevel=3,
    )


def online_kernel() -> Any | None:
    """The compiled module when ``VRIRL_NATIVE=1`` asks for it and it builds, else None
    (with one warning per reason where it does not build)."""
    if not enabled():
        return None
    module, why = build()
    if module is None:
        _warn_once(why)
    return module
