"""The seed's optimiser: plain minibatch SGD for Algorithms 1 and 2, on the one loop.

No centring, no schedule, no preconditioning: the gradient and the step the seed follows,
for the sweeps that reproduce its Figures 2-5 (``vrirl.experiments.sweep``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch

from vrirl.backups import at_level
from vrirl.demos import as_pairs
from vrirl.equations import boltzmann_log_prob, reward_from_f, taken_log_prob
from vrirl.fit.loop import LoopConfig, Update, train
from vrirl.fit.rl import k_schedule, level_at, require_max_backup
from vrirl.result import FitResult
from vrirl.vr import VRModel, require_vr_model

__all__ = ["PAPER_BATCH", "SGDNLL", "SGD_LR", "SGDLeastSquares", "sgd_irl", "sgd_rl"]

Row = dict[str, Any]

PAPER_BATCH = 50
"""The seed's minibatch size for stochastic gradient descent."""
SGD_LR = 0.1
"""Step size of the ``"sgd"`` optimiser (plain SGD, no momentum, no schedule): the best of
{0.01, 0.1, 0.3} on the quick grid for both RL and IRL; pass ``lr`` to use another."""


class SGDNLL:
    """Eq. 11 per pair on ``batch_size`` pairs drawn uniformly with replacement; Q* from
    eq. 6 only on the batch's successors. The step-0 row's loss is on a fixed probe of at
    most 20 000 pairs."""

    def __init__(
        self, model: VRModel, states: Any, actions: Any, beta: float, batch_size: int, seed: int
    ) -> None:
        mdp = model.mdp
        pairs = as_pairs(states, actions, mdp.n_states, mdp.n_actions, mdp.n_rows)
        self.model, self.beta, self.batch_size = model, beta, batch_size
        self.s, self.a = pairs.states.to(model.device), pairs.actions.to(model.device)
        self.gen = torch.Generator(device="cpu").manual_seed(seed)

    def _nll(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        logp = boltzmann_log_prob(self.model.q(s), self.beta)  # eq. 9
        return -taken_log_prob(logp, a).mean()  # eq. 11 per pair

    def start(self) -> Update:
        with torch.no_grad():
            n = self.s.numel()
            probe = torch.randint(n, (min(n, 20_000),), generator=self.gen)
            return Update(float(self._nll(self.s[probe], self.a[probe])))

    def backward(self, step: int) -> Update:
        idx = torch.randint(self.s.numel(), (self.batch_size,), generator=self.gen)
        idx = idx.to(self.model.device)
        loss = self._nll(self.s.index_select(0, idx), self.a.index_select(0, idx))
        loss.backward()
        return Update(loss.detach())

    def holdout_loss(self) -> None:
        return None


class SGDLeastSquares:
    """Algorithm 1's plain loss on ``batch_size`` states drawn uniformly:
    ``(1/B) sum_b (R(s_b) - r(s_b))^2`` with ``r = f - gamma GeneralizedSoftmax(k)(Q*)``
    (eq. 8; Q* from eq. 6), the level following ``k_schedule`` over the steps."""

    def __init__(
        self, model: VRModel, rewards: Any, k: Any, steps: int, batch_size: int, seed: int
    ) -> None:
        n_states = model.mdp.n_states
        r_obs = torch.as_tensor(rewards, dtype=torch.float32).to(model.device).reshape(-1)
        if r_obs.numel() != n_states:
            raise ValueError(f"rewards: expected S={n_states} values, got {r_obs.numel()}")
        self.model, self.rewards, self.steps, self.batch_size = model, r_obs, steps, batch_size
        self.schedule = k_schedule(k)
        self.gen = torch.Generator(device="cpu").manual_seed(seed)

    def _loss(self, s: torch.Tensor, level: float | None) -> torch.Tensor:
        model = self.model
        v = at_level(level)(model.q(s), dim=-1)
        r = reward_from_f(model.f(s), v, model.gamma, model.terminal(s))  # eq. 8
        return (self.rewards.index_select(0, s) - r).square().mean()

    def _row(self, level: float | None) -> Row:
        return {"k": math.inf if level is None else level}

    def start(self) -> Update:
        level = level_at(self.schedule, 0, self.steps)
        with torch.no_grad():
            s = torch.arange(self.model.mdp.n_states, device=self.model.device)
            return Update(float(self._loss(s, level)), self._row(level))

    def backward(self, step: int) -> Update:
        level = level_at(self.schedule, step, self.steps)
        n_states = self.model.mdp.n_states
        idx = torch.randint(n_states, (self.batch_size,), generator=self.gen)
        loss = self._loss(idx.to(self.model.device), level)
        loss.backward()
        return Update(loss.detach(), self._row(level))

    def holdout_loss(self) -> None:
        return None


def sgd_irl(
    model: VRModel,
    states: Any,
    actions: Any,
    *,
    beta: float,
    steps: int,
    lr: float = SGD_LR,
    batch_size: int = PAPER_BATCH,
    eval_fn: Callable[[VRModel], Row] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callable[[Row], None] | None = None,
) -> FitResult:
    """Algorithm 2 by plain minibatch SGD: the seed's optimiser.

    Each update draws ``batch_size`` demonstrated pairs uniformly with replacement and
    descends ``-(1/B) sum_b log softmax_a(beta Q*(s_b, .))[a_b]`` (eqs. 9, 11), with Q* from
    eq. 6 evaluated only on the batch's successors. No centring term and no schedule: the
    likelihood cannot see a constant in f, so f may drift slowly; Pearson does not either.

    Args:
        model: updated in place.
        states, actions: as ``fit_irl`` accepts them (pairs or trajectories).
        beta: the demonstrator's inverse temperature b.
        steps: updates; lr: SGD step size; batch_size: pairs per update.
        eval_fn, eval_every, seed, callback: as in ``fit_irl`` (rows at step 0, every
            ``eval_every`` and the last step).

    Returns:
        ``FitResult`` with the last step's parameters in the model.
    """
    require_vr_model(model, "sgd_irl")
    objective = SGDNLL(model, states, actions, beta, batch_size, seed)
    cfg = LoopConfig(steps=steps, lr=lr, optimizer="sgd", floor=None, eval_every=eval_every)
    return train(model, objective, cfg, eval_fn=eval_fn, callback=callback)


def sgd_rl(
    model: VRModel,
    rewards: Any,
    *,
    steps: int,
    k: Any = "anneal",
    lr: float = SGD_LR,
    batch_size: int = PAPER_BATCH,
    eval_fn: Callable[[VRModel], Row] | None = None,
    eval_every: int = 100,
    seed: int = 0,
    callback: Callable[[Row], None] | None = None,
) -> FitResult:
    """Algorithm 1 by plain minibatch SGD: the seed's optimiser.

    Each update draws ``batch_size`` states uniformly and descends the plain gradient of
    ``(1/B) sum_b (R(s_b) - r(s_b))^2`` with ``r = f - gamma GeneralizedSoftmax(k)(Q*)``
    (eq. 8 with a differentiable backup; Q* from eq. 6), the level ``k`` following
    ``vrirl.fit.k_schedule`` over training progress. Unlike ``fit_rl`` there is no
    preconditioning: this is the gradient the seed follows.

    Args:
        model: updated in place. rewards: observed ``R(s)`` ``[S]``.
        steps, k, lr, batch_size, eval_fn, eval_every, seed, callback: as in ``sgd_irl``
            and ``fit_rl``.

    Returns:
        ``FitResult`` whose rows also carry ``k`` (inf for the hard max).
    """
    require_vr_model(model, "sgd_rl")
    require_max_backup(model, "sgd_rl")
    objective = SGDLeastSquares(model, rewards, k, steps, batch_size, seed)
    cfg = LoopConfig(steps=steps, lr=lr, optimizer="sgd", floor=None, eval_every=eval_every)
    return train(model, objective, cfg, eval_fn=eval_fn, callback=callback)
