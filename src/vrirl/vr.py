"""The VR function and the model built on it (the seed's eqs. 5-8).

A network ``f(s) = r(s) + gamma V*(s)`` (eq. 5) on standardised state features gives

    Q*(s, a) = sum_s' P(s'|s, a) f(s')     (eq. 6)
    V*(s)    = backup_a Q*(s, a)            (eq. 7)
    r(s)     = f(s) - gamma V*(s)           (eq. 8)

(with ``V* = 0`` and ``r = f`` on a tabular model's terminal states: ``vrirl.equations``)
and these satisfy the Bellman optimality equation for every parameter value, so fitting
never runs value iteration.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from vrirl.activations import Tanh
from vrirl.backups import Backup, GeneralizedSoftmax, LogSumExp, Max, get_backup
from vrirl.checkpoint import content_digest, digest_intact, load_plain
from vrirl.checks import as_integer, nonnegative_float, seed_number
from vrirl.device import resolve_device
from vrirl.equations import boltzmann_log_prob, continuation, reward_from_f
from vrirl.mdp import ContinuousModel, TabularMDP
from vrirl.report import atomic_torch_save
from vrirl.transitions import Transitions, terminal_of, transitions_for

__all__ = ["ACTIVATIONS", "VRFunction", "VRModel", "require_vr_model", "resolve_device"]

_ACTIVATIONS = {"tanh": Tanh, "relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU, "silu": nn.SiLU}
ACTIVATIONS: tuple[str, ...] = tuple(_ACTIVATIONS)
"""The hidden nonlinearities ``VRFunction`` accepts (every config offers exactly these)."""


class VRFunction(nn.Module):
    """``f(x)``: standardisation, then a linear map or an MLP to one output.

    Args:
        n_in: feature dimension d.
        hidden: hidden layer widths; ``()`` gives a linear f.
        activation: one of tanh, relu, elu, gelu, silu.
        mean, std: ``[d]`` standardisation statistics (std entries of 0 are treated as 1).
    """

    def __init__(
        self,
        n_in: int,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        mean: torch.Tensor | None = None,
        std: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation: expected one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        listed = hasattr(hidden, "__iter__") and not isinstance(hidden, str)
        widths = [as_integer(h) for h in hidden] if listed else [None]
        if any(h is None or h <= 0 for h in widths):
            raise ValueError(f"hidden: expected a sequence of positive widths, got {hidden!r}")
        hidden = tuple(int(h) for h in widths)  # type: ignore[arg-type]
        self.hidden = hidden
        self.activation = activation
        mean = torch.zeros(n_in) if mean is None else mean.float()
        std = torch.ones(n_in) if std is None else std.float()
        std = torch.where(std > 0, std, torch.ones_like(std))
        self.register_buffer("mean", mean.clone())
        self.register_buffer("std", std.clone())
        layers: list[nn.Module] = []
        width = n_in
        for h in hidden:
            # float32 whatever torch's default dtype: the features and kernels are float32.
            layers += [nn.Linear(width, h, dtype=torch.float32), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, 1, dtype=torch.float32))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [..., d]`` -> ``f [...]``."""
        return self.layers((x - self.mean) / self.std).squeeze(-1)


class VRModel(nn.Module):
    """A VR function on a known transition model, with ``q``, ``value``, ``reward``, ``policy``.

    Args:
        mdp: the known transition model: a ``TabularMDP`` (full or partial), a continuous
            model (``vrirl.dynamics.StepModel``, ``AffineModel`` or any
            ``ContinuousModel``), or a user's ``vrirl.transitions.Transitions``.
        hidden: hidden widths of f; ``()`` is a linear f. Default ``(64, 64)``: the
            seed's object-grid reward is not linear in its distance features.
        activation: nonlinearity of the hidden layers (default ``"tanh"``).
        backup: ``"max"`` (eq. 7, default), ``"logsumexp"`` or a ``Backup``.
        device: ``"cpu"``, ``"cuda"``, ``"auto"``/None (CUDA when present); the MDP's
            tensors follow the model.
        seed: seed of the parameter initialisation (the global RNG is left untouched).
        out_scale: multiplies the initial weights and bias of f's output layer (default
            1: PyTorch's own initialisation). Below 1, f starts nearly flat, so Q* and the
            Boltzmann policy (eq. 9) start nearly uniform, as a MaxEnt reward does from
            zero, and the first updates follow the likelihood's gradient (eq. 11) rather
            than undo a random f; 0 makes f exactly 0. ``IRL_OUT_SCALE`` is the IRL
            experiments' choice (``vrirl.fit.irl``).

    All outputs are float32 tensors on the model's device and carry autograd unless
    called under ``torch.no_grad()``. ``states=None`` means every modelled state.
    """

    def __init__(
        self,
        mdp: TabularMDP | ContinuousModel | Transitions,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        backup: str | Backup = "max",
        device: str | torch.device | None = "auto",
        seed: int = 0,
        out_scale: float = 1.0,
    ) -> None:
        super().__init__()
        dev = resolve_device(device)
        self.backup = get_backup(backup)
        self.seed = seed_number(seed, negative=True)  # torch's generator takes any
        self.out_scale = float(out_scale)
        if not (math.isfinite(self.out_scale) and self.out_scale >= 0):
            raise ValueError(f"out_scale: expected a finite number >= 0, got {out_scale!r}")
        # The one question this model asks of its transition model; a plug-in answers it.
        self.transitions = transitions_for(mdp).to(dev)
        self.mdp = self.transitions.mdp
        n_in, mean, std = self.transitions.inputs()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.f_net = VRFunction(n_in, hidden, activation, mean=mean, std=std)
        if self.out_scale != 1.0:
            with torch.no_grad():
                for p in self.f_net.layers[-1].parameters():
                    p.mul_(self.out_scale)
        self.f_net.to(dev)

    @property
    def is_tabular(self) -> bool:
        """True when states are indices of enumerated states (a ``TabularMDP``); False for
        state vectors (a continuous model)."""
        return bool(self.transitions.is_tabular)

    # ------------------------------------------------------------------------- basics
    @property
    def device(self) -> torch.device:
        """The device of the parameters and the MDP's tensors."""
        return self.f_net.mean.device

    @property
    def gamma(self) -> float:
        """The MDP's discount factor."""
        return self.mdp.gamma

    def _states(self, states: Any) -> torch.Tensor | None:
        return self.transitions.states(states)

    def f(self, rows: Any = None) -> torch.Tensor:
        """Eq. 5's VR function: on feature rows (tabular; ``[N]`` for None, else ``[B]``)
        or on state vectors ``[B, d]`` (continuous) -> ``[B]``."""
        return self.transitions.f(self.f_net, rows)

    # ------------------------------------------------------------------ eqs. 6 to 8
    def q(self, states: Any = None) -> torch.Tensor:
        """Eq. 6: ``Q*(s, a) = sum_k probs[s,a,k] f(successors[s,a,k])`` -> ``[B, A]``.

        ``states``: int ``[B]`` indices (tabular) or float ``[B, d]`` vectors (continuous).
        """
        return self._q(self._states(states))

    def _q(self, s: torch.Tensor | None) -> torch.Tensor:
        """Eq. 6 for already checked states (the fits' inner loop)."""
        return self.transitions.q(self, s)

    def terminal(self, states: Any = None) -> torch.Tensor | None:
        """The terminal mask bool ``[B]`` of ``states`` (a ``TabularMDP``'s), or None when
        the model has none."""
        return terminal_of(self.transitions, self._states(states))

    def value(self, states: Any = None) -> torch.Tensor:
        """Eq. 7: ``V*(s) = backup_a Q*(s, a)`` -> ``[B]``; 0 on terminal states."""
        s = self._states(states)
        return continuation(self.backup(self._q(s), dim=-1), terminal_of(self.transitions, s))

    def reward(self, states: Any = None) -> torch.Tensor:
        """Eq. 8: ``r(s) = f(s) - gamma V*(s)`` -> ``[B]``; ``r = f`` on terminal states."""
        s = self._states(states)
        f_s = self.transitions.f_at(self.f_net, s)
        v = self.backup(self._q(s), dim=-1)
        return reward_from_f(f_s, v, self.gamma, terminal_of(self.transitions, s))

    def log_policy(self, beta: float = 1.0, states: Any = None) -> torch.Tensor:
        """Eq. 9 in log form: ``log softmax_a(beta Q*(s, a))`` -> ``[B, A]``; ``beta`` finite
        and >= 0 (0 is the uniform policy)."""
        return boltzmann_log_prob(self.q(states), nonnegative_float(beta, "beta"))

    def policy(self, beta: float = 1.0, states: Any = None) -> torch.Tensor:
        """Eq. 9: the Boltzmann policy ``softmax_a(beta Q*(s, a))`` -> ``[B, A]``; ``beta``
        a finite number >= 0 (``ValueError`` otherwise; 0 is the uniform policy)."""
        return self.log_policy(beta, states).exp()

    # ----------------------------------------------------------------- persistence
    def config(self) -> dict[str, Any]:
        """The constructor arguments needed to rebuild this model (without the MDP)."""
        backup = self.backup
        return {
            "hidden": list(self.f_net.hidden),
            "activation": self.f_net.activation,
            "backup": type(backup).__name__,
            "backup_k": getattr(backup, "k", None),
            "seed": self.seed,
            # Only the start of a fit depends on it: recorded when it is not the default.
            **({} if self.out_scale == 1.0 else {"out_scale": self.out_scale}),
        }

    def save(self, path: str | os.PathLike[str], include_mdp: bool = True) -> None:
        """Write parameters, configuration and (by default) the MDP, atomically, with the
        SHA-256 of the contents (``vrirl.checkpoint.content_digest``), checked by ``load``.

        A continuous model's dynamics are code, not arrays: only the parameters and the
        configuration are saved, and ``load`` needs ``mdp=``.
        """
        mdp_arrays = self.transitions.payload() if include_mdp else None
        payload: dict[str, Any] = {
            "format": "vrirl.VRModel/1",
            "config": self.config(),
            "state_dict": {k: v.cpu() for k, v in self.state_dict().items()},
        }
        if mdp_arrays is not None:
            payload["mdp"] = mdp_arrays
        # The checkpoints' SHA-256 of the contents: torch.load checks no CRC, so without it
        # a flipped bit in a parameter would load as another number.
        payload["digest"] = content_digest(payload)
        atomic_torch_save(payload, path)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        mdp: TabularMDP | None = None,
        device: str | torch.device | None = "cpu",
    ) -> VRModel:
        """Rebuild a saved model; ``mdp`` overrides (or supplies) the saved MDP.

        Read with ``weights_only=True`` (a model file may come from someone else; no code
        is unpickled). Raises ``ValueError`` naming ``path`` for a file that is unreadable,
        truncated, not a vrirl model, or whose parameters do not fit the MDP.
        """
        try:
            payload = load_plain(path)
        except ValueError as exc:
            raise ValueError(f"{path}: not a readable vrirl model ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != "vrirl.VRModel/1":
            raise ValueError(f"{path}: not a vrirl model file")
        if not digest_intact(payload):
            raise ValueError(
                f"{path}: unreadable, truncated or corrupt (its contents do not match the "
                "digest saved with them)"
            )
        cfg, state = payload.get("config"), payload.get("state_dict")
        if not isinstance(cfg, dict) or not isinstance(state, dict):
            raise ValueError(f"{path}: not a vrirl model file (no config or parameters)")
        if mdp is None:
            if "mdp" not in payload:
                raise ValueError(f"{path}: saved without its MDP; pass mdp=")
            arrays = payload["mdp"]
            try:
                if not isinstance(arrays, dict):
                    raise TypeError(f"expected arrays, got {type(arrays).__name__}")
                mdp = TabularMDP(**arrays)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{path}: its saved MDP is invalid ({exc})") from None
        try:
            model = cls(
                mdp,
                hidden=tuple(cfg["hidden"]),
                activation=cfg["activation"],
                backup=_backup_from_config(cfg, path),
                device=device,
                seed=cfg["seed"],
                out_scale=cfg.get("out_scale", 1.0),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ValueError) and str(exc).startswith(f"{path}:"):
                raise
            what = f"missing {exc}" if isinstance(exc, KeyError) else str(exc)
            raise ValueError(f"{path}: its configuration cannot be rebuilt ({what})") from None
        # load_state_dict's own error spans several lines and names no file; the usual
        # cause is a model saved for an MDP with other features.
        own = model.state_dict()
        for key, value in own.items():
            param = state.get(key)
            if not isinstance(param, torch.Tensor) or param.shape != value.shape:
                if param is None:
                    got = "missing"
                elif isinstance(param, torch.Tensor):
                    got = f"of shape {tuple(param.shape)}"
                else:
                    got = f"a {type(param).__name__}"
                raise ValueError(
                    f"{path}: parameter {key} is {got}, this model needs shape "
                    f"{tuple(value.shape)} (saved for another MDP or network?)"
                )
            if param.is_floating_point() and not bool(torch.isfinite(param).all()):
                raise ValueError(f"{path}: parameter {key} holds NaN or inf")
        extra = sorted(set(state) - set(own), key=str)
        if extra:
            raise ValueError(f"{path}: unexpected parameter {extra[0]}")
        model.load_state_dict(state)
        return model


def _backup_from_config(cfg: dict[str, Any], path: Any) -> Backup:
    """The backup a saved configuration names; an unknown one is refused, not guessed."""
    name = cfg["backup"]
    if name == "GeneralizedSoftmax":
        return GeneralizedSoftmax(float(cfg["backup_k"]))
    known = {"Max": Max, "LogSumExp": LogSumExp}
    if name not in known:
        raise ValueError(
            f"{path}: saved with backup {name!r}, which vrirl cannot rebuild (known: Max, "
            "LogSumExp, GeneralizedSoftmax); load it with VRModel(...) and load_state_dict"
        )
    return known[name]()


def require_vr_model(model: Any, fit: str) -> None:
    """``TypeError`` naming ``model`` where it is no ``VRModel`` (an MDP given in its
    place failed deep inside with an ``AttributeError``)."""
    if not isinstance(model, VRModel):
        raise TypeError(f"model: {fit} fits a VRModel, got {type(model).__name__}")
