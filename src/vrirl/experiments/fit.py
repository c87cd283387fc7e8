"""IRL on a user's own tabular MDP and demonstrations: load the MDP (an ``.npz`` file, or a
gymnasium environment's own model) and the demonstrations (an ``.npz`` file, imitation
Trajectories or a Minari dataset), fit the VR function by maximum likelihood (Algorithm 2),
and measure it."""

from __future__ import annotations

import difflib
import pickle
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vrirl.backups import Max
from vrirl.checkpoint import CheckpointError
from vrirl.config import path as path_arg
from vrirl.demos import DemoPairs, as_pairs, demo_moves, split_holdout
from vrirl.equations import boltzmann_log_prob
from vrirl.experiments.config import (
    IRLTraining,
    Network,
    Run,
    fraction,
    option,
    positive_float,
)
from vrirl.extras import require
from vrirl.fit import IRL_OUT_SCALE, fit_irl
from vrirl.interop import from_gymnasium, from_imitation, from_minari
from vrirl.mdp import TabularMDP
from vrirl.memory import MemoryPlan, plan_tabular_irl
from vrirl.metrics import epic, expected_value_difference, nll_per_step, pearson, spearman
from vrirl.result import FitResult
from vrirl.solvers import max_sweeps
from vrirl.vr import VRModel

__all__ = [
    "FitConfig",
    "FitProblem",
    "FitRun",
    "InputError",
    "load_demos",
    "load_mdp",
    "load_problem",
    "plan_fit",
    "run_fit",
]


@dataclass
class FitConfig(Run, IRLTraining, Network):
    """Configuration of one fit on a user's files (``vrirl fit`` offers each field as a
    flag): the files, the demonstrator's motion model, and as in ``GridConfig`` the VR
    function (``Network``), the fit (``Training``) and the seed and device (``Run``)."""

    # None: not given. load_problem needs demos and one of mdp and gym; a command line may
    # take them from --resume.
    mdp: Path | None = field(
        default=None,
        metadata=option(
            "MDP .npz file: successors [S,A,K], probs [S,A,K], features [N,d], gamma; optional "
            "true_reward [S], terminal [S] (required unless --gym)",
            parse=path_arg,
        ),
    )
    gym: str | None = field(
        default=None,
        metadata=option(
            "a gymnasium environment id whose model is env.unwrapped.P (FrozenLake-v1, "
            "Taxi-v3, CliffWalking-v0), in place of --mdp: its transitions, terminal states, "
            "one-hot features and, where it is paid on arrival, its true reward (the 'gym' "
            "extra)",
            metavar="ENV_ID",
        ),
    )
    gamma: float | None = field(
        default=None,
        metadata=option(
            "discount of the --gym environment's model (default 0.9; an --mdp file holds its own)",
            parse=fraction,
        ),
    )
    demos: Path | None = field(
        default=None,
        metadata=option(
            "demonstrations: an .npz file (states, actions), a pickled list of imitation "
            "Trajectories (.pkl; unpickling runs code, so only files you trust), an imitation "
            "dataset directory, or a Minari dataset directory (required)",
            parse=path_arg,
        ),
    )
    beta: float = field(
        default=1.0, metadata=option("demonstrator's inverse temperature b", parse=positive_float)
    )
    motion: str = field(
        default="boltzmann", metadata=option("motion model", choices=("boltzmann", "maxent"))
    )
    extra: dict[str, Any] = field(default_factory=dict)
    """Further keyword arguments for ``fit_irl`` (checkpointing, chunking; not a flag)."""


class InputError(ValueError):
    """A file, an environment or their contents, that the fit cannot use.

    ``field`` names the ``FitConfig`` field (``"mdp"``, ``"gym"``, ``"gamma"`` or
    ``"demos"``); the message starts with the file's path (or the environment's id).
    """

    def __init__(self, field_name: str, path: Path | None, message: str) -> None:
        super().__init__(message if path is None else f"{path}: {message}")
        self.field = field_name


def require_solvable(
    mdp: TabularMDP, reward: Any, field_name: str, path: Path | None, what: str
) -> None:
    """``InputError`` (``field_name``, ``path``) where value iteration on ``mdp`` with
    ``reward [S]`` could not reach its tolerance (a gamma too near 1: ``max_sweeps``): for
    a command to tell before its fits, whose work a solve after them would throw away."""
    r_max = float(np.abs(np.asarray(reward, dtype=np.float64)).max(initial=0.0))
    try:
        max_sweeps(mdp.gamma, r_max, mdp.n_actions, what=what)
    except ValueError as exc:
        raise InputError(field_name, path, str(exc)) from None


@dataclass
class FitProblem:
    """The loaded inputs: the MDP, the demonstrations (arrays, or lists of per-trajectory
    arrays) and, if known, the true reward."""

    mdp: TabularMDP
    states: Any
    actions: Any
    true_reward: np.ndarray | None = None
    moves: dict[str, Any] | None = None  # demo_moves_check: the moves the demos show


@dataclass
class FitRun:
    """What ``run_fit`` produced: metrics (JSON-ready), arrays, the model and the fit."""

    metrics: dict[str, Any]
    arrays: dict[str, Any]
    model: VRModel
    result: FitResult


def _first_line(exc: BaseException) -> str:
    """An exception's message as one line (the CLI prints errors on one line)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _load_npz(
    path: Path | None,
    keys: tuple[str, ...],
    name: str,
    optional: tuple[str, ...] = (),
    unread: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Every array of the ``.npz`` file ``path``, which must hold ``keys`` and may hold
    ``optional``. Other arrays are allowed, except one named almost as one of those (a
    misspelt ``terminals`` would leave the model without its terminal states, without a
    word) and those of ``unread`` (name -> why no file of this kind reads it).

    Loaded with ``allow_pickle=False``: a file may come from someone else, and unpickling
    runs arbitrary code, so an object array is refused, by name.
    """
    unread = unread or {}
    if path is None:
        raise InputError(name, None, f"{name}: no file given")
    if not path.is_file():
        raise InputError(name, path, "a folder, not a file" if path.is_dir() else "no such file")
    # The file is opened here, not by np.load: np.load leaves its own handle open when
    # the zip archive turns out to be corrupt.
    try:
        fh = open(path, "rb")  # closed by the with block below
    except OSError as exc:
        raise InputError(name, path, f"cannot be read ({exc.strerror or exc})") from None
    with fh:
        try:
            data = np.load(fh, allow_pickle=False)
        except Exception as exc:  # numpy raises many kinds for a file that is not an .npz
            if "allow_pickle" in str(exc):  # numpy's answer to any file that is neither
                raise InputError(
                    name,
                    path,
                    "not an .npz file: neither a zip archive nor .npy data (pickled data is "
                    "refused)",
                ) from None
            raise InputError(name, path, f"not a readable .npz file ({_first_line(exc)})") from None
        if not isinstance(data, np.lib.npyio.NpzFile):  # np.load reads .npy as one array
            raise InputError(name, path, "an .npy array, not an .npz archive of named arrays")
        found: dict[str, Any] = {}
        with data:
            for k in data.files:
                try:
                    found[k] = data[k]
                except Exception as exc:  # a pickled, truncated or corrupt member
                    if "allow_pickle" in str(exc):
                        reason = (
                            "holds pickled Python objects, which are refused (save numeric arrays)"
                        )
                    else:
                        reason = f"is unreadable ({_first_line(exc)})"
                    raise InputError(name, path, f"array {k!r} {reason}") from None
    missing = [k for k in keys if k not in found]
    if missing:
        raise InputError(name, path, f"missing array(s) {', '.join(missing)}")
    for k in found:
        # Other arrays are the user's own (notes, a seed) and left alone; but one named
        # almost as an array the file may hold is a misspelling, which would change the
        # fit without a word (``terminals``: no terminal states).
        close = difflib.get_close_matches(k, keys + optional, n=1, cutoff=0.8)
        if k not in keys + optional and close:
            raise InputError(name, path, f"unknown array {k!r} (did you mean {close[0]!r}?)")
        if k in unread:
            raise InputError(name, path, f"array {k!r}: {unread[k]}")
    for k in keys:
        # A member that is not .npy data comes back as raw bytes.
        if not isinstance(found[k], np.ndarray):
            raise InputError(name, path, f"{k!r} is not a numpy array")
    return found


def _gamma(value: np.ndarray, path: Path | None, name: str = "mdp") -> float:
    """The ``gamma`` array of an MDP file as a float (the constructor checks its range)."""
    if value.size != 1 or value.dtype.kind not in "iuf":
        what = f"shape {value.shape}" if value.size != 1 else f"dtype {value.dtype}"
        raise InputError(name, path, f"gamma: expected one number in [0, 1), got {what}")
    return float(value.reshape(-1)[0])


def _true_reward(
    value: np.ndarray, n_states: int, path: Path | None, name: str = "mdp"
) -> np.ndarray:
    """The optional ``true_reward`` as finite float64 ``[S]``."""
    if value.dtype.kind not in "iuf":
        raise InputError(name, path, f"true_reward: expected numbers, got dtype {value.dtype}")
    if sum(n > 1 for n in value.shape) > 1:  # flattened, another axis order would pair
        # rewards with other states (a row or column of S values is one order alone)
        raise InputError(
            name,
            path,
            f"true_reward: expected shape [S={n_states}] (or a row or column of it), got "
            f"{tuple(value.shape)}",
        )
    if value.size != n_states:
        raise InputError(name, path, f"true_reward has {value.size} values, S={n_states}")
    r = value.astype(np.float64).reshape(-1)
    bad = np.flatnonzero(~np.isfinite(r))
    if bad.size:
        raise InputError(name, path, f"true_reward[{int(bad[0])}] = {r[bad[0]]} is not finite")
    return r


GYM_GAMMA = 0.9
"""The discount of a ``--gym`` environment's model when none is given (gymnasium states
none)."""


def _gym_problem(env_id: str, gamma: float | None) -> tuple[TabularMDP, np.ndarray | None]:
    """The MDP of gymnasium environment ``env_id`` (``vrirl.interop.from_gymnasium``) and
    its arrival reward (None where it depends on the state or action left)."""
    try:
        gym = require("gymnasium", "--gym")
    except ImportError as exc:
        raise InputError("gym", None, f"{env_id}: {exc}") from None
    try:
        env = gym.make(env_id)
    except Exception as exc:  # gymnasium's NameNotFound, VersionNotFound, a missing dependency
        raise InputError(
            "gym", None, f"{env_id}: no such gymnasium environment ({_first_line(exc)})"
        ) from None
    try:
        g = from_gymnasium(env, gamma=GYM_GAMMA if gamma is None else gamma)
    except (ValueError, TypeError) as exc:
        raise InputError("gym", None, f"{env_id}: {_first_line(exc)}") from None
    finally:
        env.close()
    return g.mdp, None if g.reward is None else g.reward.numpy()


def load_demos(path: Path | None) -> tuple[Any, Any]:
    """The demonstrations in ``path``: ``(states, actions)`` arrays of an ``.npz`` file, or
    per-trajectory lists (``vrirl.interop``) of a pickled list of imitation Trajectories
    (``.pkl``/``.pickle``), an imitation dataset directory (``imitation.data.serialize.
    save``'s, holding ``dataset_info.json``) or a Minari dataset directory.

    A pickle is unpickled (it runs code: the help says so); ``.npz`` files never are.

    Raises:
        InputError: (``"demos"``) naming the path that is missing, unreadable, of the
            wrong kind, or needs an extra that is not installed.
    """
    if path is None:
        raise InputError("demos", None, "demos: no file given")
    try:
        if path.is_dir():
            if (path / "dataset_info.json").is_file():
                serialize = require("imitation.data.serialize", "an imitation dataset")
                return from_imitation(serialize.load(path))
            if not ((path / "data").is_dir() or path.name == "data"):
                # Minari's own answer ("No data found in data path") names no format.
                raise InputError(
                    "demos",
                    path,
                    "a folder that is neither an imitation dataset (dataset_info.json) nor "
                    "a Minari dataset (data/); demonstrations in a file are an .npz of "
                    "states and actions",
                )
            return from_minari(path)
        if path.suffix.lower() in (".pkl", ".pickle"):
            return from_imitation(_unpickle(path))
    except InputError:
        raise
    except Exception as exc:  # the libraries' own errors for a dataset they cannot read
        raise InputError("demos", path, _first_line(exc)) from None
    weights = "not read from a file (per-trajectory weights are fit_irl's weights=)"
    demos = _load_npz(path, ("states", "actions"), "demos", unread={"weights": weights})
    return demos["states"], demos["actions"]


def _unpickle(path: Path) -> Any:
    """The list of imitation Trajectories pickled in ``path`` (imitation must be there for
    the pickle to name its classes)."""
    require("imitation.data.types", "a pickle of imitation Trajectories")
    if not path.is_file():
        raise InputError("demos", path, "no such file")
    try:
        with open(path, "rb") as fh:
            data = pickle.load(fh)
    except Exception as exc:  # pickle raises many kinds for a file that is not one
        raise InputError(
            "demos", path, f"not a readable pickle of imitation Trajectories ({_first_line(exc)})"
        ) from None
    if not isinstance(data, list | tuple):
        raise InputError(
            "demos",
            path,
            f"expected a pickled list of imitation Trajectories, got a {type(data).__name__}",
        )
    return data


def load_problem(cfg: FitConfig) -> FitProblem:
    """Read the MDP, from ``cfg.mdp`` (arrays ``successors``, ``probs``, ``features``,
    ``gamma``; optional ``true_reward``, ``terminal``) or the gymnasium environment
    ``cfg.gym`` (discount ``cfg.gamma``), and the demonstrations ``cfg.demos``
    (``load_demos``).

    Everything is checked here, before anything is planned or written: the MDP by
    ``TabularMDP``, the demonstrations against its S and A by ``vrirl.demos.as_pairs``.

    Raises:
        InputError: naming the file or environment that is not given, missing, unreadable
            or inconsistent.
    """
    if cfg.gym is not None:
        if cfg.mdp is not None:
            raise InputError("gym", None, f"{cfg.gym}: give --gym or --mdp, not both")
        mdp, true_r = _gym_problem(cfg.gym, cfg.gamma)
    else:
        if cfg.gamma is not None:
            raise InputError("gamma", None, "only with --gym (an --mdp file holds its own gamma)")
        mdp, true_r = load_mdp(cfg.mdp)
    if true_r is not None and mdp.is_full:
        # The EVD solves the MDP once the fit is done: a gamma too near 1 for that is
        # refused now, not after the fit.
        if cfg.gym is not None:
            try:
                require_solvable(mdp, true_r, "gym", None, "the EVD")
            except InputError as exc:
                raise InputError("gym", None, f"{cfg.gym}: {exc}") from None
        require_solvable(mdp, true_r, "mdp", cfg.mdp, "the EVD")
    states, actions = load_demos(cfg.demos)
    try:
        pairs = as_pairs(states, actions, mdp.n_states, mdp.n_actions, mdp.n_rows)
    except (ValueError, TypeError) as exc:
        raise InputError("demos", cfg.demos, _first_line(exc)) from None
    return FitProblem(mdp, states, actions, true_r, demo_moves_check(mdp, states, actions, pairs))


def demo_moves_check(
    mdp: TabularMDP, states: Any, actions: Any, pairs: DemoPairs
) -> dict[str, Any]:
    """How many of the moves the demonstrations show (``vrirl.demos.demo_moves``: what
    followed each pair, where they say) the MDP gives probability 0: ``{"checked": T,
    "zero_probability": Z, "first": {"trajectory", "step", "state", "action",
    "next_state"} or None}``. IRL reads only the (s, a) pairs, so such moves change no
    number; but demonstrations the model cannot produce are seldom of that model.

    Where the MDP has terminal states, also the pairs that act in one
    (``"in_terminal_state"``, ``"first_in_terminal_state": {"trajectory", "state",
    "action"}`` or None): the episode ends on arrival, so no demonstrator acts there, and
    the likelihood would score such a pair with transitions no episode follows. ``pairs``:
    ``as_pairs`` of ``states, actions``, which the caller checked them with."""
    moves = demo_moves(states, actions)
    zero = np.zeros(0, bool)
    if len(moves.states):
        in_range = (moves.next_states >= 0) & (moves.next_states < mdp.n_rows)
        p = mdp.probability(moves.states, moves.actions, np.where(in_range, moves.next_states, 0))
        zero = ~in_range | (p.cpu().numpy() <= 0)
    first = None
    if zero.any():
        i = int(np.flatnonzero(zero)[0])
        first = {
            "trajectory": int(moves.trajectory[i]),
            "step": int(moves.step[i]),
            "state": int(moves.states[i]),
            "action": int(moves.actions[i]),
            "next_state": int(moves.next_states[i]),
        }
    found = {"checked": len(moves.states), "zero_probability": int(zero.sum()), "first": first}
    if mdp.terminal is not None and bool(mdp.terminal.any()):
        ended = mdp.terminal.cpu()[pairs.states.cpu()]
        found["in_terminal_state"] = int(ended.sum())
        found["first_in_terminal_state"] = None
        if ended.any():
            i = int(ended.nonzero()[0, 0])
            found["first_in_terminal_state"] = {
                "trajectory": int(pairs.group[i]),
                "state": int(pairs.states[i]),
                "action": int(pairs.actions[i]),
            }
    return found


MDP_ARRAYS = ("successors", "probs", "features", "gamma")
MDP_OPTIONAL = ("true_reward", "terminal")
"""The arrays of an MDP ``.npz`` file (``load_mdp``): those it must hold, and may."""


def load_mdp(path: Path | None, name: str = "mdp") -> tuple[TabularMDP, np.ndarray | None]:
    """The MDP ``.npz`` file ``path`` (arrays ``successors``, ``probs``, ``features``,
    ``gamma``; optional ``true_reward [S]``, ``terminal [S]``) and its true reward (None
    if it has none).

    Raises:
        InputError: (field ``name``) naming the file that is missing, unreadable or invalid.
    """
    raw = _load_npz(path, MDP_ARRAYS, name, MDP_OPTIONAL)
    gamma = _gamma(raw["gamma"], path, name)
    try:
        mdp = TabularMDP(
            raw["successors"], raw["probs"], raw["features"], gamma, terminal=raw.get("terminal")
        )
    except (ValueError, TypeError) as exc:
        raise InputError(name, path, _first_line(exc)) from None
    true_r = raw.get("true_reward")
    if true_r is not None:
        if not isinstance(true_r, np.ndarray):
            raise InputError(name, path, "'true_reward' is not a numpy array")
        true_r = _true_reward(true_r, mdp.n_states, path, name)
    return mdp, true_r


def plan_fit(
    cfg: FitConfig, problem: FitProblem, world_size: int = 1, chunk_rows: int | None = None
) -> MemoryPlan:
    """The per-process memory plan of ``run_fit(cfg, problem)`` on ``world_size`` ranks."""
    mdp = problem.mdp
    return plan_tabular_irl(
        mdp.n_states,
        mdp.n_actions,
        mdp.n_successors,
        mdp.n_features,
        cfg.hidden,
        n_rows=mdp.n_rows,
        n_pairs=_n_actions_given(problem.actions),
        world_size=world_size,
        chunk_rows=chunk_rows,
        batch_size=cfg.batch_size,
    )


def _n_actions_given(actions: Any) -> int:
    """The entries of ``actions``: an array's size (padding included, a bound), or the
    total length of per-trajectory arrays."""
    if isinstance(actions, list | tuple):
        return int(sum(np.size(a) for a in actions))
    return int(np.asarray(actions).size)


_DEMO_ARGUMENTS = ("states", "actions", "weights", "demos")
"""The names ``fit_irl``'s messages start with when the demonstrations are at fault."""


def run_fit(
    cfg: FitConfig,
    problem: FitProblem,
    callback: Callable[[dict[str, Any]], None] | None = None,
) -> FitRun:
    """Fit a VR function to ``problem``'s demonstrations and measure it.

    Args:
        cfg: the fit; ``cfg.extra`` goes to ``fit_irl`` as keywords.
        problem: from ``load_problem``; with a true reward, the fit's history records the
            recovered reward's Pearson correlation and the metrics compare the two.
        callback: called with each history row (for progress).

    Returns:
        ``FitRun``: ``metrics`` (``nll`` per step of the demonstrations, steps, seconds,
        and with a true reward ``pearson``, ``spearman`` and, on a full MDP, ``evd`` and
        ``epic``; with terminal states among others also ``pearson_nonterminal`` and
        ``spearman_nonterminal``, over the non-terminal states: f's constant moves the
        terminal rewards by c and the others by c (1 - gamma), which moves the
        correlations over all states but not these, nor EVD or EPIC), ``arrays``
        (``r``, ``v``, ``q``, ``policy``, ``true_r``), the model, the fit.

    Raises:
        InputError: for the demonstrations, when ``fit_irl`` refuses them (its message
            names ``states``, ``actions`` or ``weights``).
        ValueError: for a network the MDP cannot take, or an unusable checkpoint
            (``vrirl.checkpoint.CheckpointError``).
    """
    mdp, true_r = problem.mdp, problem.true_reward
    model = VRModel(
        mdp,
        hidden=cfg.hidden,
        activation=cfg.activation,
        device=cfg.device,
        seed=cfg.seed,
        out_scale=IRL_OUT_SCALE,
    )
    kwargs: dict[str, Any] = {**cfg.extra, **cfg.given()}
    eval_fn = None
    if true_r is not None:
        r_dev = torch.as_tensor(true_r, dtype=torch.float64)

        def eval_fn(m: VRModel) -> dict[str, Any]:
            return {"pearson": pearson(m.reward(), r_dev)}

    try:
        # The pairs once: the fit and the report's NLLs read them.
        pairs = as_pairs(problem.states, problem.actions, mdp.n_states, mdp.n_actions, mdp.n_rows)
        result = fit_irl(
            model,
            pairs,
            None,
            beta=cfg.beta,
            motion=cfg.motion,
            batch_size=cfg.batch_size,
            holdout=cfg.holdout,
            eval_fn=eval_fn,
            eval_every=cfg.eval_every,
            seed=cfg.seed,
            callback=callback,
            **kwargs,
        )
    except CheckpointError:
        raise
    except ValueError as exc:
        # fit_irl names the argument it refuses: the demonstrations' are the file's fault,
        # the others (batch_size, optimizer, ...) the options'.
        if str(exc).split(":", 1)[0] not in _DEMO_ARGUMENTS:
            raise
        raise InputError("demos", cfg.demos, str(exc)) from None
    with torch.no_grad():
        q = model.q()
        r = model.reward()
        v = model.value()
        logp = boltzmann_log_prob(q, cfg.beta).cpu()
    metrics: dict[str, Any] = {
        "nll": nll_per_step(logp, pairs.states, pairs.actions),  # every pair, most trained on
        "steps": result.steps,
        "best_step": result.best_step,
        "stopped_early": result.stopped_early,
        "fit_seconds": result.seconds,
        "seed": cfg.seed,
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "config": asdict(cfg),
    }
    # The trajectories the fit held out (its own draw): never trained on, but their loss
    # chose the step kept, so this is a validation score, not a test one.
    _, held = split_holdout(pairs, cfg.holdout, cfg.seed)
    if held is not None:
        metrics["nll_holdout"] = nll_per_step(logp, held.states, held.actions)
    if problem.moves is not None:
        metrics["demo_moves"] = problem.moves
    arrays: dict[str, Any] = {"r": r, "v": v, "q": q, "policy": logp.exp()}
    if true_r is not None:
        metrics["pearson"] = pearson(r, true_r)
        metrics["spearman"] = spearman(r, true_r)
        inner = None if mdp.terminal is None else ~mdp.terminal.cpu().numpy()
        if inner is not None and 0 < inner.sum() < inner.size:
            # f + c moves r by c (1 - gamma) off the terminal states and by c on them, a
            # shaping no policy sees, so the correlations over all states depend on the
            # fit's arbitrary constant; over the other states they do not.
            r_in = r.double().cpu().numpy()[inner]
            metrics["pearson_nonterminal"] = pearson(r_in, true_r[inner])
            metrics["spearman_nonterminal"] = spearman(r_in, true_r[inner])
        if mdp.is_full:
            metrics["evd"] = expected_value_difference(mdp, true_r, r.double().cpu())
            if not isinstance(model.backup, Max):
                # EVD plans the reward as an optimal agent would (the hard max); a soft
                # backup's model (--motion maxent) acts by its own Q, whose return is this.
                metrics["evd_own_backup"] = expected_value_difference(
                    mdp, true_r, r.double().cpu(), q_recovered=q.double().cpu()
                )
            metrics["epic"] = epic(r.double().cpu(), true_r, mdp)
        arrays["true_r"] = true_r
    return FitRun(metrics, arrays, model, result)
