"""Fuzzing the ``.npz`` files of ``vrirl fit``: ``vrirl.experiments.fit.load_problem`` and
the command line.

The contract: a valid pair of files loads; anything else (missing keys, wrong shapes,
pickled objects, truncated or random bytes, flipped bits) raises ``InputError`` naming the
file and its flag's field, on one line, and ``vrirl fit`` prints that line and exits 2.
"""

from __future__ import annotations

import io
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from conftest import random_mdp
from test_fuzz_demos import N_ACTIONS, N_STATES, invalid_demos
from test_fuzz_mdp import invalid_mdp_inputs, mdp_arrays
from test_fuzz_settings import SCALES, assert_one_line, fuzz, run_cli
from vrirl.cli import main
from vrirl.experiments.fit import FitConfig, InputError, load_problem

REQUIRED = {"mdp": ("successors", "probs", "features", "gamma"), "demos": ("states", "actions")}


def _npz_bytes(arrays: dict[str, Any], compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def _mdp_dict(parts: tuple[np.ndarray, ...]) -> dict[str, Any]:
    succ, probs, feats, gamma = parts
    return {"successors": succ, "probs": probs, "features": feats, "gamma": gamma}


GOOD_MDP = random_mdp(n_states=N_STATES, n_actions=N_ACTIONS, k=2, d=3, seed=4)
GOOD_MDP_ARRAYS = {
    "successors": GOOD_MDP.successors.numpy(),
    "probs": GOOD_MDP.probs.numpy(),
    "features": GOOD_MDP.features.numpy(),
    "gamma": np.float64(GOOD_MDP.gamma),
}
GOOD_DEMOS = {"states": np.arange(12) % N_STATES, "actions": np.arange(12) % N_ACTIONS}


def _load(mdp: bytes, demos_file: bytes) -> Any:
    """``load_problem`` on the two files' bytes, written to a fresh folder."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = Path(tmp) / "mdp.npz", Path(tmp) / "demos.npz"
        paths[0].write_bytes(mdp)
        paths[1].write_bytes(demos_file)
        return load_problem(FitConfig(mdp=paths[0], demos=paths[1]))


# ------------------------------------------------------------------------- valid files
@SCALES
def test_valid_files_load(scale: int) -> None:
    @fuzz(60, scale)
    @given(mdp_arrays(), st.booleans(), st.sampled_from(["none", "flat", "column"]), st.data())
    def check(parts: tuple[np.ndarray, ...], compressed: bool, reward: str, data: Any) -> None:
        arrays = _mdp_dict(parts)
        n_states = parts[0].shape[0]
        if reward != "none":
            r = np.linspace(-1.0, 1.0, n_states)
            arrays["true_reward"] = r if reward == "flat" else r[:, None]
        arrays["notes"] = np.arange(3)  # extra arrays are allowed
        rng = np.random.default_rng(0)
        d = {
            "states": rng.integers(0, n_states, 9),
            "actions": rng.integers(0, parts[0].shape[1], 9),
        }
        problem = _load(_npz_bytes(arrays, compressed), _npz_bytes(d, data.draw(st.booleans())))
        assert problem.mdp.n_states == n_states
        assert np.array_equal(problem.states, d["states"])
        if reward != "none":
            assert problem.true_reward.shape == (n_states,)

    check()


# ----------------------------------------------------------------------- invalid files
def _saveable(value: Any) -> Any:
    """What ``np.savez`` stores for ``value`` (tensors as arrays)."""
    return value.numpy() if hasattr(value, "numpy") and not isinstance(value, np.ndarray) else value


@st.composite
def corrupt_bytes(draw: st.DrawFn, good: bytes) -> bytes:
    """``good`` truncated, overwritten with random bytes, or replaced by another kind of
    file altogether."""
    kind = draw(st.sampled_from(["truncated", "random", "npy", "pickle", "not npy member"]))
    if kind == "truncated":
        return good[: draw(st.integers(0, len(good) - 1))]
    if kind == "random":
        prefix = draw(st.sampled_from([b"", b"PK\x03\x04", b"\x93NUMPY", b"\x80\x04"]))
        return prefix + draw(st.binary(max_size=512))
    if kind == "npy":
        buf = io.BytesIO()
        np.save(buf, np.arange(draw(st.integers(0, 5))))
        return buf.getvalue()
    if kind == "pickle":
        return pickle.dumps({"successors": [1, 2]})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:  # members that are not .npy data
        for name in REQUIRED["mdp"] + REQUIRED["demos"]:
            z.writestr(f"{name}.npy", draw(st.binary(max_size=64)))
    return buf.getvalue()


@st.composite
def invalid_mdp_file(draw: st.DrawFn) -> tuple[bytes, str | None]:
    """Bytes of a bad MDP file and, where known, a word its message must contain."""
    kind = draw(st.sampled_from(["missing keys", "bad arrays", "pickled", "reward", "bytes"]))
    if kind == "missing keys":
        drop = draw(st.lists(st.sampled_from(REQUIRED["mdp"]), min_size=1, unique=True))
        arrays = {k: v for k, v in GOOD_MDP_ARRAYS.items() if k not in drop}
        return _npz_bytes(arrays), drop[0]
    if kind == "bad arrays":  # every invalid model of test_fuzz_mdp, as a file
        (succ, probs, feats, gamma), name, _ = draw(invalid_mdp_inputs())
        arrays = _plain({"successors": succ, "probs": probs, "features": feats, "gamma": gamma})
        # A list [0.9] is no gamma for the API, but saved it is a valid one-number array.
        assume(not (arrays["gamma"].dtype.kind == "f" and arrays["gamma"].size == 1))
        pickled = any(a.dtype == object for a in arrays.values())
        return _npz_bytes(arrays), "pickled" if pickled else name
    if kind == "pickled":
        key = draw(st.sampled_from([*REQUIRED["mdp"], "true_reward", "notes"]))
        arrays = dict(GOOD_MDP_ARRAYS)
        arrays[key] = np.array([{"a": 1}, None], dtype=object)
        return _npz_bytes(arrays), "pickled"
    if kind == "reward":
        bad = draw(
            st.sampled_from(
                [
                    np.full(N_STATES, np.nan),
                    np.ones(N_STATES + 1),
                    np.array(["x"] * N_STATES),
                    np.ones((N_STATES, 2)),
                    np.r_[np.ones(N_STATES - 1), np.inf],
                ]
            )
        )
        return _npz_bytes({**GOOD_MDP_ARRAYS, "true_reward": bad}), "true_reward"
    return draw(corrupt_bytes(_npz_bytes(GOOD_MDP_ARRAYS))), None


def _plain(arrays: dict[str, Any]) -> dict[str, Any]:
    """Values ``np.savez`` can store without guessing: ragged lists become object arrays,
    scalars 0-d arrays."""
    out = {}
    for k, v in arrays.items():
        try:
            out[k] = np.asarray(_saveable(v))
        except ValueError:  # ragged
            out[k] = np.array(v, dtype=object)
    return out


@SCALES
def test_invalid_mdp_files_are_refused_naming_the_file(scale: int) -> None:
    good_demos = _npz_bytes(GOOD_DEMOS)

    @fuzz(200, scale)
    @given(invalid_mdp_file())
    def check(case: tuple[bytes, str | None]) -> None:
        content, word = case
        with pytest.raises(InputError) as info:
            _load(content, good_demos)
        assert info.value.field == "mdp"
        assert_one_line(str(info.value), "mdp.npz: ", *([word] if word else []))

    check()


@st.composite
def invalid_demos_file(draw: st.DrawFn) -> tuple[bytes, str | None]:
    kind = draw(st.sampled_from(["missing keys", "bad arrays", "pickled", "bytes"]))
    if kind == "missing keys":
        drop = draw(st.lists(st.sampled_from(REQUIRED["demos"]), min_size=1, unique=True))
        return _npz_bytes({k: v for k, v in GOOD_DEMOS.items() if k not in drop}), drop[0]
    if kind == "bad arrays":  # every invalid demonstration of test_fuzz_demos, as a file
        states, actions, name = draw(invalid_demos())
        arrays = _plain({"states": states, "actions": actions})
        pickled = any(a.dtype == object for a in arrays.values())
        return _npz_bytes(arrays), "pickled" if pickled else name
    if kind == "pickled":
        key = draw(st.sampled_from(REQUIRED["demos"]))
        return _npz_bytes({**GOOD_DEMOS, key: np.array([[1], [1, 2]], dtype=object)}), "pickled"
    return draw(corrupt_bytes(_npz_bytes(GOOD_DEMOS))), None


@SCALES
def test_invalid_demonstration_files_are_refused_naming_the_file(scale: int) -> None:
    good_mdp = _npz_bytes(GOOD_MDP_ARRAYS)

    @fuzz(200, scale)
    @given(invalid_demos_file())
    def check(case: tuple[bytes, str | None]) -> None:
        content, word = case
        with pytest.raises(InputError) as info:
            _load(good_mdp, content)
        assert info.value.field == "demos"
        assert_one_line(str(info.value), "demos.npz: ", *([word] if word else []))

    check()


@SCALES
def test_a_flipped_byte_is_refused_or_changes_nothing(scale: int) -> None:
    """The zip archive's CRC-32 guards every array: a flipped byte anywhere in the file is
    either refused or falls where it changes nothing that is read."""
    good = {
        k: _npz_bytes(GOOD_MDP_ARRAYS, compressed=k == "compressed")
        for k in ("plain", "compressed")
    }

    @fuzz(100, scale)
    @given(st.sampled_from(sorted(good)), st.data())
    def check(kind: str, data: Any) -> None:
        content = bytearray(good[kind])
        pos = data.draw(st.integers(0, len(content) - 1))
        content[pos] ^= data.draw(st.integers(1, 255))
        try:
            problem = _load(bytes(content), _npz_bytes(GOOD_DEMOS))
        except InputError as exc:
            assert_one_line(str(exc), "mdp.npz: ")
            return
        assert np.array_equal(problem.mdp.successors.numpy(), GOOD_MDP_ARRAYS["successors"])
        assert np.array_equal(problem.mdp.probs.numpy(), GOOD_MDP_ARRAYS["probs"])
        assert np.array_equal(problem.mdp.features.numpy(), GOOD_MDP_ARRAYS["features"])
        assert problem.mdp.gamma == GOOD_MDP.gamma

    check()


# ------------------------------------------------------------------------ command line
@SCALES
def test_vrirl_fit_prints_one_line_and_exits_2_for_bad_files(scale: int) -> None:
    good = {"mdp": _npz_bytes(GOOD_MDP_ARRAYS), "demos": _npz_bytes(GOOD_DEMOS)}

    @fuzz(25, scale)
    @given(st.sampled_from(["mdp", "demos"]), st.data())
    def check(which: str, data: Any) -> None:
        bad = data.draw(invalid_mdp_file() if which == "mdp" else invalid_demos_file())[0]
        with tempfile.TemporaryDirectory() as tmp:
            files = {k: Path(tmp) / f"{k}.npz" for k in good}
            for k, path in files.items():
                path.write_bytes(bad if k == which else good[k])
            argv = ["fit", "--mdp", str(files["mdp"]), "--demos", str(files["demos"])]
            code, err = run_cli(main, [*argv, "--quiet", "--out", str(Path(tmp) / "out")])
            assert code == 2, err
            assert_one_line(err, f"--{which}", str(files[which]))
            assert not (Path(tmp) / "out").exists()  # refused before anything is written

    check()
