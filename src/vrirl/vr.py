"""The VR function and the model built on it (the seed's eqs. 5-8).

A network ``f(s) = r(s) + gamma V*(s)`` (eq. 5) on standardised state features gives

    Q*(s, a) = sum_s' P(s'|s, a) f(s')     (eq. 6)
    V*(s)    = backup_a Q*(s, a)            (eq. 7)
    r(s)     = f(s) - gamma V*(s)           (eq. 8)

and these satisfy the Bellman optimality equation for every parameter value, so fitting
never runs value iteration.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from vrirl.backups import Backup, GeneralizedSoftmax, LogSumExp, Max, get_backup
from vrirl.device import resolve_device
from vrirl.dynamics import continuous_q
from vrirl.equations import boltzmann_log_prob, expect, reward_from_f
from vrirl.mdp import ContinuousModel, TabularMDP, as_tensor
from vrirl.report import atomic_torch_save

__all__ = ["VRFunction", "VRModel", "resolve_device"]

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU, "silu": nn.SiLU}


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
        hidden = tuple(int(h) for h in hidden)
        if any(h <= 0 for h in hidden):
            raise ValueError(f"hidden: widths must be positive, got {hidden}")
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
            layers += [nn.Linear(width, h), _ACTIVATIONS[activation]()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x [..., d]`` -> ``f [...]``."""
        return self.layers((x - self.mean) / self.std).squeeze(-1)


class VRModel(nn.Module):
    """A VR function on a known transition model, with ``q``, ``value``, ``reward``, ``policy``.

    Args:
        mdp: a ``TabularMDP`` (full or partial).
        hidden: hidden widths of f; ``()`` is a linear f. Default ``(64, 64)``: the
            seed's object-grid reward is not linear in its distance features.
        activation: nonlinearity of the hidden layers (default ``"tanh"``).
        backup: ``"max"`` (eq. 7, default), ``"logsumexp"`` or a ``Backup``.
        device: ``"cpu"``, ``"cuda"``, ``"auto"``/None (CUDA when present); the MDP's
            tensors follow the model.
        seed: seed of the parameter initialisation (the global RNG is left untouched).

    All outputs are float32 tensors on the model's device and carry autograd unless
    called under ``torch.no_grad()``. ``states=None`` means every modelled state.
    """

    def __init__(
        self,
        mdp: TabularMDP,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        backup: str | Backup = "max",
        device: str | torch.device | None = "auto",
        seed: int = 0,
    ) -> None:
        super().__init__()
        dev = resolve_device(device)
        self.backup = get_backup(backup)
        self.seed = int(seed)
        if isinstance(mdp, TabularMDP):
            self.mdp = mdp.to(dev)
            feats = self.mdp.features
            n_in = feats.shape[1]
            mean = feats.mean(0).cpu()
            std = feats.std(0, unbiased=False).cpu() if feats.shape[0] > 1 else None
        elif isinstance(mdp, ContinuousModel):
            # continuous hook: state vectors are the features (vrirl.continuous).
            self.mdp = mdp.to(dev) if hasattr(mdp, "to") else mdp
            n_in = int(mdp.state_dim)
            mean = getattr(mdp, "feature_mean", None)
            std = getattr(mdp, "feature_std", None)
        else:
            raise TypeError(
                f"mdp: expected a TabularMDP or a ContinuousModel, got {type(mdp).__name__}"
            )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.f_net = VRFunction(n_in, hidden, activation, mean=mean, std=std)
        self.f_net.to(dev)

    @property
    def is_tabular(self) -> bool:
        """True for a ``TabularMDP``; False for a continuous model (state vectors)."""
        return isinstance(self.mdp, TabularMDP)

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
        if states is None:
            return None
        s = as_tensor(states, torch.int64, "states").to(self.device).reshape(-1)
        if s.numel() and (int(s.min()) < 0 or int(s.max()) >= self.mdp.n_states):
            raise ValueError(
                f"states: indices must lie in [0, S={self.mdp.n_states}), got range "
                f"[{int(s.min())}, {int(s.max())}]"
            )
        return s

    def f(self, rows: Any = None) -> torch.Tensor:
        """Eq. 5's VR function on feature rows: ``[N]`` for None, else ``[B]``."""
        feats = self.mdp.features
        if rows is None:
            return self.f_net(feats)
        r = as_tensor(rows, torch.int64, "rows").to(self.device).reshape(-1)
        return self.f_net(feats.index_select(0, r))

    # ------------------------------------------------------------------ eqs. 6 to 8
    def q(self, states: Any = None) -> torch.Tensor:
        """Eq. 6: ``Q*(s, a) = sum_k probs[s,a,k] f(successors[s,a,k])`` -> ``[B, A]``.

        ``states``: int ``[B]`` indices (tabular) or float ``[B, d]`` vectors (continuous).
        """
        if not self.is_tabular:  # continuous: memory-bounded chunks (vrirl.dynamics)
            return continuous_q(self, states)
        return self._q(self._states(states))

    def _q(self, s: torch.Tensor | None) -> torch.Tensor:
        mdp = self.mdp
        succ = mdp.successors if s is None else mdp.successors.index_select(0, s)
        probs = mdp.probs if s is None else mdp.probs.index_select(0, s)
        if s is not None and 2 * succ.numel() < mdp.n_rows:
            # Few states: evaluate f only on the rows their successors reach.
            rows, inverse = torch.unique(succ, return_inverse=True)
            return expect(self.f(rows), inverse, probs)
        # One pass of f over every row, then a gather: O(S A K + net(N)).
        return expect(self.f(), succ, probs)

    def value(self, states: Any = None) -> torch.Tensor:
        """Eq. 7: ``V*(s) = backup_a Q*(s, a)`` -> ``[B]``."""
        return self.backup(self.q(states), dim=-1)

    def reward(self, states: Any = None) -> torch.Tensor:
        """Eq. 8: ``r(s) = f(s) - gamma V*(s)`` -> ``[B]``."""
        if not self.is_tabular:  # continuous hook: f evaluated on the state vectors
            x = torch.as_tensor(states, dtype=torch.float32, device=self.device)
            return self.f_net(x) - self.gamma * self.value(x)
        s = self._states(states)
        f_s = self.f(s) if s is not None else self.f(torch.arange(self.mdp.n_states))
        return reward_from_f(f_s, self.backup(self._q(s), dim=-1), self.gamma)

    def log_policy(self, beta: float = 1.0, states: Any = None) -> torch.Tensor:
        """Eq. 9 in log form: ``log softmax_a(beta Q*(s, a))`` -> ``[B, A]``."""
        return boltzmann_log_prob(self.q(states), beta)

    def policy(self, beta: float = 1.0, states: Any = None) -> torch.Tensor:
        """Eq. 9: the Boltzmann policy ``softmax_a(beta Q*(s, a))`` -> ``[B, A]``."""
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
        }

    def save(self, path: str | os.PathLike[str], include_mdp: bool = True) -> None:
        """Write parameters, configuration and (by default) the MDP, atomically.

        A continuous model's dynamics are code, not arrays: only the parameters and the
        configuration are saved, and ``load`` needs ``mdp=``.
        """
        include_mdp = include_mdp and self.is_tabular

        payload: dict[str, Any] = {
            "format": "vrirl.VRModel/1",
            "config": self.config(),
            "state_dict": {k: v.cpu() for k, v in self.state_dict().items()},
        }
        if include_mdp:
            mdp = self.mdp
            payload["mdp"] = {
                "successors": mdp.successors.cpu(),
                "probs": mdp.probs.cpu(),
                "features": mdp.features.cpu(),
                "gamma": mdp.gamma,
            }
        atomic_torch_save(payload, path)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        mdp: TabularMDP | None = None,
        device: str | torch.device | None = "cpu",
    ) -> VRModel:
        """Rebuild a saved model; ``mdp`` overrides (or supplies) the saved MDP."""
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ValueError(f"{path}: not a readable vrirl model ({exc})") from exc
        if not isinstance(payload, dict) or payload.get("format") != "vrirl.VRModel/1":
            raise ValueError(f"{path}: not a vrirl model file")
        if mdp is None:
            if "mdp" not in payload:
                raise ValueError(f"{path}: saved without its MDP; pass mdp=")
            mdp = TabularMDP(**payload["mdp"])
        cfg = payload["config"]
        model = cls(
            mdp,
            hidden=tuple(cfg["hidden"]),
            activation=cfg["activation"],
            backup=_backup_from_config(cfg, path),
            device=device,
            seed=cfg["seed"],
        )
        model.load_state_dict(payload["state_dict"])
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
