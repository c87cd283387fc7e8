"""Checkpoints of a fit: everything needed to continue it as if it had never stopped.

A checkpoint holds the parameters, the optimiser's and the scheduler's state, the step,
every random state (torch's CPU and CUDA generators, numpy's, Python's and the fit's own
``torch.Generator``), the early-stopping state, the history so far and the fit's
configuration, including fingerprints of the MDP and the data. It is written atomically
(``vrirl.report.atomic_torch_save``: a temporary file, then a rename), so a run killed at
any moment leaves the previous checkpoint or the new one.

Loading checks the format, the SHA-256 digest of the contents saved with them
(``content_digest``) and the saved configuration against the caller's, so a truncated or
corrupted file, a checkpoint of another grid or of another model is refused with a
message that names the file and the first differences. It reads with
``torch.load(weights_only=True)``: tensors and plain containers, never pickled code.
"""

from __future__ import annotations

import hashlib
import math
import os
import random
import struct
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vrirl.parallel import all_reduce_mod64
from vrirl.report import atomic_torch_save

__all__ = [
    "FORMAT",
    "CheckpointError",
    "config_differences",
    "content_digest",
    "digest_intact",
    "load_checkpoint",
    "load_plain",
    "mdp_fingerprint",
    "pairs_fingerprint",
    "plain",
    "rng_states",
    "save_checkpoint",
    "set_rng_states",
    "vector_fingerprint",
]

FORMAT = "vrirl.checkpoint/1"
# Saved floats (gamma, a learning rate) compare to round-off.
_REL_TOL = 1e-6
_BLOCK = 1 << 20  # entries per chunk of a fingerprint: bounded temporaries on any S


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, unreadable or from a different fit."""


# --------------------------------------------------------------------------- contents
def plain(obj: Any) -> Any:
    """Numpy and tensor scalars to Python numbers, recursively (infinities kept).

    ``torch.load(weights_only=True)`` reads only plain containers, numbers and tensors.
    """
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(plain(v) for v in obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _feed(h: Any, obj: Any) -> None:
    """Feed ``obj`` (what ``plain`` returns) to the hash ``h``: type, size and content of
    every leaf, so that two different states never feed the same bytes."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().reshape(-1)
        if t.numel() and t.stride(0) != 1:  # a lone element may carry any stride
            t = t.clone(memory_format=torch.contiguous_format)
        h.update(f"T{t.dtype}{tuple(obj.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy())  # the buffer itself, no copy
    elif isinstance(obj, Mapping):
        h.update(f"D{len(obj)}:".encode())
        for k, v in obj.items():  # insertion order, which saving and loading keep
            _feed(h, k)
            _feed(h, v)
    elif isinstance(obj, list | tuple):
        h.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)}:".encode())
        for v in obj:
            _feed(h, v)
    elif isinstance(obj, bool) or obj is None:
        h.update(f"B{obj}:".encode())
    elif isinstance(obj, int):
        h.update(f"I{obj}:".encode())
    elif isinstance(obj, float):
        h.update(b"F" + struct.pack("<d", obj))
    elif isinstance(obj, str):
        data = obj.encode("utf-8", "surrogatepass")
        h.update(f"S{len(data)}:".encode() + data)
    else:  # what else weights_only can read (a dtype, a device, bytes): by its repr
        text = repr(obj).encode("utf-8", "surrogatepass")
        h.update(f"R{type(obj).__name__}{len(text)}:".encode() + text)


def load_plain(path: str | os.PathLike[str]) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU: tensors and plain containers,
    never pickled code (a model or checkpoint may come from someone else).

    Raises ``ValueError`` with the reason in one line. For a file that is not plain data
    that is torch's refusal and what it refused, without its advice to load with
    ``weights_only=False`` (which would run the file's code) and without the warnings it
    prints about a foreign pickle's protocol.
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        text = str(exc).strip()
        if not text:
            raise ValueError(type(exc).__name__) from exc
        if text.startswith("Weights only load failed"):
            what = text.split("WeightsUnpickler error:", 1)[-1].strip().splitlines()
            found = next((line.strip() for line in what if line.strip()), "")
            raise ValueError(f"not plain tensors and containers: {found}") from exc
        raise ValueError(text.splitlines()[0]) from exc


def content_digest(state: Mapping[str, Any]) -> str:
    """SHA-256 of a checkpoint's contents (without its ``digest`` entry).

    ``torch.load`` does not verify the checksums of a zip archive's records, so a flipped
    bit in a tensor loads silently as a different number; the digest, saved with the state
    and compared on loading, turns that into a refusal.
    """
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in state.items() if k != "digest"})
    return h.hexdigest()


def digest_intact(payload: dict[str, Any]) -> bool:
    """Pop ``payload``'s saved ``digest`` and say whether the rest still matches it (True
    for files written before digests existed, which have none)."""
    digest = payload.pop("digest", None)
    try:
        return digest is None or digest == content_digest(payload)
    except Exception:  # e.g. a tensor whose stored shape or strides were damaged
        return False


def rng_states(generator: torch.Generator | None = None) -> dict[str, Any]:
    """The global random states (torch CPU and CUDA, numpy, Python) and ``generator``'s."""
    # The legacy global state is what np.random.* callers share, so it is what to save.
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    py_version, py_state, py_gauss = random.getstate()
    states: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": [py_version, list(py_state), py_gauss],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    if generator is not None:
        states["generator"] = generator.get_state()
    return states


def set_rng_states(states: dict[str, Any], generator: torch.Generator | None = None) -> None:
    """Restore what ``rng_states`` returned (the CUDA part only where CUDA is in use)."""
    torch.set_rng_state(states["torch"])
    npy = states["numpy"]
    np.random.set_state(  # noqa: NPY002
        (
            npy["kind"],
            npy["keys"].numpy().astype(np.uint32),
            npy["pos"],
            npy["has_gauss"],
            npy["cached_gaussian"],
        )
    )
    version, state, gauss = states["python"]
    random.setstate((version, tuple(state), gauss))
    if "cuda" in states and torch.cuda.is_available() and torch.cuda.is_initialized():
        cuda = states["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
    if generator is not None and "generator" in states:
        generator.set_state(states["generator"])


# ------------------------------------------------------------------------ fingerprints
def _signed(c: int) -> int:
    return c - (1 << 64) if c >= 1 << 63 else c


# splitmix64's constants, as int64 (its arithmetic wraps modulo 2^64, as int64 does).
_GOLDEN = _signed(0x9E3779B97F4A7C15)
_MUL1 = _signed(0xBF58476D1CE4E5B9)
_MUL2 = _signed(0x94D049BB133111EB)
_MOD64 = 1 << 64


def _shr(z: torch.Tensor, n: int) -> torch.Tensor:
    """Logical right shift of int64 ``z`` (torch's ``>>`` copies the sign bit)."""
    return (z >> n) & ((1 << (64 - n)) - 1)


def _mix(z: torch.Tensor) -> torch.Tensor:
    """splitmix64's finaliser: a bijection of 64-bit words whose every output bit
    depends on every input bit."""
    z = z + _GOLDEN
    z = (z ^ _shr(z, 30)) * _MUL1
    z = (z ^ _shr(z, 27)) * _MUL2
    return z ^ _shr(z, 31)


def _bits(x: torch.Tensor) -> torch.Tensor:
    """The flat values' bit patterns as int64 (floats by their IEEE bits, not rounded)."""
    flat = x.detach().reshape(-1).contiguous()
    if flat.dtype == torch.bool:
        return flat.to(torch.int64)
    view = {8: torch.int64, 4: torch.int32, 2: torch.int16, 1: torch.int8}[flat.element_size()]
    return flat.view(view).to(torch.int64)


def _hash_sum(x: torch.Tensor, offset: int = 0) -> int:
    """``sum_i mix(mix(i) ^ bits(x_i)) mod 2^64`` over the flat index ``i`` (from ``offset``).

    A hash of the values and their positions that is a sum, so the parts of a sharded
    array (each with its global ``offset``) add up to the whole array's, exactly. Any
    change of a value's bits or of its position changes it but with probability 2^-64.
    """
    flat = _bits(x)
    total = 0
    for i in range(0, flat.numel(), _BLOCK):
        part = flat[i : i + _BLOCK]
        idx = torch.arange(i + offset, i + offset + part.numel(), device=part.device)
        total += int(_mix(_mix(idx) ^ part).sum())
    return total % _MOD64


def _hex(h: int) -> str:
    return f"{h % _MOD64:016x}"


def _blocks_of(x: torch.Tensor) -> Iterator[tuple[int, torch.Tensor]]:
    per_row = max(1, x[0].numel()) if x.shape[0] else 1
    step = max(1, _BLOCK // per_row)
    for i in range(0, x.shape[0], step):
        yield i, x[i : i + step]


def mdp_fingerprint(mdp: Any, shard: Any = None) -> dict[str, Any]:
    """Shapes, gamma, dtypes and position-keyed hashes (``_hash_sum``) of a tabular MDP's
    successors, probabilities and features.

    With a ``TabularShard`` each rank hashes its own states and rows (successors in the
    global numbering, positions global) and the hashes are summed over ranks, so every
    rank, and a single process over the whole MDP, gets the same fingerprint, exactly.
    """
    n_actions, k = mdp.n_actions, mdp.n_successors
    if shard is None:
        s_lo, s_hi, g_lo, n_states = 0, mdp.n_states, 0, mdp.n_states
        r_lo, r_hi, row_offset, n_rows = 0, mdp.n_rows, 0, mdp.n_rows
        local_rows = None
    else:
        (s_lo, s_hi), (g_lo, _), n_states = shard.states, shard.global_states, shard.n_states
        (r_lo, r_hi), n_rows = shard.rows, shard.n_rows
        row_offset = sum(shard.row_counts[: shard.rank])
        local_rows = shard.local_rows
    hashes = [0, 0, 0]
    succ, probs = mdp.successors[s_lo:s_hi], mdp.probs[s_lo:s_hi]
    per_state = n_actions * k
    for i, block in _blocks_of(succ):
        glob = block if local_rows is None else local_rows.to(block.device)[block]
        offset = (g_lo + i) * per_state
        hashes[0] += _hash_sum(glob, offset)
        hashes[1] += _hash_sum(probs[i : i + block.shape[0]], offset)
    feats = mdp.features[r_lo:r_hi]
    for i, block in _blocks_of(feats):
        hashes[2] += _hash_sum(block, (row_offset + i) * mdp.n_features)
    # The terminal mask of the own states, keyed by their global index like the rest, and
    # how many states it marks.
    ends = mdp.terminal
    if ends is not None:
        hashes += [_hash_sum(ends[s_lo:s_hi], g_lo), int(ends[s_lo:s_hi].sum())]
    else:
        hashes += [0, 0]
    hashes = all_reduce_mod64(hashes, mdp.device) if shard is not None else hashes
    # Only a mask that marks some state enters the fingerprint: an MDP without terminal
    # states keeps the fingerprint (and the checkpoints) it always had.
    extra = {} if hashes[4] == 0 else {"terminal_hash": _hex(hashes[3])}
    return {
        "n_states": int(n_states),
        "n_actions": int(n_actions),
        "n_successors": int(k),
        "n_rows": int(n_rows),
        "n_features": int(mdp.n_features),
        "gamma": float(mdp.gamma),
        "dtypes": [str(mdp.successors.dtype), str(mdp.probs.dtype), str(mdp.features.dtype)],
        "successors_hash": _hex(hashes[0]),
        "probs_hash": _hex(hashes[1]),
        "features_hash": _hex(hashes[2]),
        **extra,
    }


def pairs_fingerprint(states: torch.Tensor, actions: torch.Tensor) -> dict[str, Any]:
    """The count and position-keyed hashes (``_hash_sum``) of demonstrated pairs."""
    return {
        "pairs": int(states.numel()),
        "states_hash": _hex(_hash_sum(states)),
        "actions_hash": _hex(_hash_sum(actions)),
    }


def vector_fingerprint(x: torch.Tensor, offset: int = 0, reduce: bool = False) -> dict[str, Any]:
    """The length, dtype and position-keyed hash (``_hash_sum``) of a vector (observed
    rewards, say).

    With ``reduce`` the vector is this rank's part, starting at global index ``offset``,
    and length and hash are summed over ranks into the whole vector's fingerprint.
    """
    n, h = x.numel(), _hash_sum(x, offset)
    if reduce:
        n, h = all_reduce_mod64([n, h], x.device)
    return {"n": int(n), "dtype": str(x.dtype), "hash": _hex(h)}


# -------------------------------------------------------------------------- comparing
def _same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):  # `==` is elementwise
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, int | float) and isinstance(b, int | float)):
            return False
        if math.isinf(a) or math.isinf(b) or math.isnan(a) or math.isnan(b):
            return a == b or (math.isnan(a) and math.isnan(b))
        return math.isclose(a, b, rel_tol=_REL_TOL, abs_tol=1e-9)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def config_differences(saved: Any, current: Any, prefix: str = "") -> list[str]:
    """``"key: saved X, now Y"`` for every leaf where two nested configurations differ."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out: list[str] = []
        for key in sorted(set(saved) | set(current), key=str):
            name = f"{prefix}{key}"
            if key not in saved:
                out.append(f"{name}: not saved, now {_short(current[key])}")
            elif key not in current:
                out.append(f"{name}: saved {_short(saved[key])}, now absent")
            else:
                out += config_differences(saved[key], current[key], f"{name}.")
        return out
    if _same(saved, current):
        return []
    name = prefix.rstrip(".")
    what = _HASHED.get(name.rsplit(".", 1)[-1])
    if what is not None:  # a fingerprint: say what differs, not only two hex numbers
        return [f"{name}: {what} differ (saved {_short(saved)}, now {_short(current)})"]
    return [f"{name}: saved {_short(saved)}, now {_short(current)}"]


# What each fingerprint's hash is of (``mdp_fingerprint``, ``pairs_fingerprint``,
# ``vector_fingerprint``), for the messages of ``config_differences``.
_HASHED = {
    "successors_hash": "the MDP's successors",
    "probs_hash": "the MDP's transition probabilities",
    "features_hash": "the MDP's features",
    "terminal_hash": "the MDP's terminal states",
    "states_hash": "the demonstrated states",
    "actions_hash": "the demonstrated actions",
    "hash": "the values",
}


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` on one line of at most ``limit`` characters: a file may hold a
    tensor or a long list where a number was expected, and errors are one line."""
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ------------------------------------------------------------------------ save / load
def save_checkpoint(path: str | os.PathLike[str], state: dict[str, Any]) -> Path:
    """Write ``state`` (with the format tag and its ``content_digest``) to ``path``
    atomically."""
    payload = {"format": FORMAT, **plain(state)}
    payload["digest"] = content_digest(payload)
    return atomic_torch_save(payload, path)


def load_checkpoint(
    path: str | os.PathLike[str],
    config: dict[str, Any] | None = None,
    kind: str | None = None,
    added: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Read a checkpoint and check it belongs to this fit.

    Args:
        path: the file.
        config: when given, the saved ``config`` must equal it (fingerprints to a relative
            1e-6).
        kind: when given, the saved ``kind`` (``"fit_irl"``, ``"fit_rl"``) must equal it.
        added: keys of ``config`` that a later version added: a file saved without one,
            before it existed, is compared without it (so an older run still resumes).

    Raises ``CheckpointError`` naming the file: missing, truncated or corrupt, not a vrirl
    checkpoint, or saved for a different fit (with the first differences).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        state = load_plain(path)
    except ValueError as exc:
        reason = f"unreadable, truncated or corrupt ({exc})"
        raise CheckpointError(f"checkpoint {path}: {reason}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path}: not a vrirl checkpoint ({FORMAT})")
    # Checkpoints written before the digest existed have none; they load as before.
    if not digest_intact(state):
        raise CheckpointError(
            f"checkpoint {path}: unreadable, truncated or corrupt (its contents do not match "
            "the digest saved with them)"
        )
    if kind is not None and state.get("kind") != kind:
        raise CheckpointError(
            f"checkpoint {path}: saved by {state.get('kind')!r}, cannot continue {kind!r}"
        )
    if config is not None:
        saved = state.get("config")
        if added and isinstance(saved, dict):
            config = {k: v for k, v in config.items() if k in saved or k not in added}
        diffs = config_differences(saved, config)
        if diffs:
            more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
            raise CheckpointError(
                f"checkpoint {path}: saved for a different fit: {'; '.join(diffs[:3])}{more}"
            )
    return state
