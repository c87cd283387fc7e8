"""interop without its extras: importing it loads none of them, and each adapter names the
extra to install in a one-line error."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import vrirl.interop as interop
from vrirl.extras import require


def test_importing_interop_loads_no_optional_library():
    code = (
        "import sys, vrirl.interop; "
        "print(sorted(m for m in ('gymnasium', 'seals', 'imitation', 'minari', "
        "'stable_baselines3') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    ("call", "blocked", "message"),
    [
        (
            lambda: interop.from_gymnasium(object()),
            "gymnasium",
            'from_gymnasium needs gymnasium: pip install "vrirl[gym]"',
        ),
        (
            lambda: interop.register_envs(),
            "gymnasium",
            'register_envs needs gymnasium: pip install "vrirl[gym]"',
        ),
        (lambda: interop.tabular_env(None, None), "gymnasium", "tabular_env needs gymnasium"),
        (
            lambda: interop.from_seals(object()),
            "seals",
            'from_seals needs seals: pip install "vrirl[seals]"',
        ),
        (
            lambda: interop.from_imitation([]),
            "imitation",
            'from_imitation needs imitation: pip install "vrirl[imitation]"',
        ),
        (
            lambda: interop.reward_net(np.zeros(2)),
            "imitation",
            'reward_net needs imitation: pip install "vrirl[imitation]"',
        ),
        (
            lambda: interop.from_minari("x"),
            "minari",
            'from_minari needs minari: pip install "vrirl[minari]"',
        ),
    ],
)
def test_a_missing_extra_is_a_one_line_error_naming_it(monkeypatch, call, blocked, message):
    # None in sys.modules makes the import fail as if the library were not installed.
    for name in list(sys.modules):
        if name == blocked or name.startswith(blocked + "."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, blocked, None)
    with pytest.raises(ImportError) as info:
        call()
    assert message in str(info.value) and "\n" not in str(info.value)


def test_an_installed_library_that_fails_to_import_keeps_its_own_error(tmp_path, monkeypatch):
    package = tmp_path / "vrirl_test_lib"
    package.mkdir()
    (package / "__init__.py").write_text("import vrirl_test_lib_missing_dependency\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(ModuleNotFoundError, match="vrirl_test_lib_missing_dependency"):
        require("vrirl_test_lib", "x")
    # A module that an installed version lacks is not a missing extra either.
    with pytest.raises(ModuleNotFoundError, match=r"json\.vrirl_absent"):
        require("json.vrirl_absent", "y")
    with pytest.raises(
        ImportError, match=r'y needs vrirl_absent_lib: pip install "vrirl\[interop\]"'
    ):
        require("vrirl_absent_lib.sub", "y")
