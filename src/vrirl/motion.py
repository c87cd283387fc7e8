"""Motion models: the demonstrator's action distribution given action values.

``Boltzmann(beta)`` is the seed's eq. 9, ``P(a|s) = exp(b Q(s,a)) / sum_a' exp(b Q(s,a'))``.
``MaxEnt`` is ``P(a|s) = exp(Q(s,a) - V(s))`` with ``V = logsumexp Q``: the same likelihood
at ``b = 1``, but it reads the reward out with the LogSumExp backup.
``Reference(beta)`` is eq. 9 against a reference measure ``pi0``,

    P(a|s) = pi0(a) exp(b Q(s,a)) / sum_a' pi0(a') exp(b Q(s,a')),

with ``pi0`` the training demonstrations' action frequencies (add-one smoothed): Q then
explains exactly what the action frequencies do not, and the likelihood gain over ``pi0``
is the reward's contribution. It may learn ``b`` (``learn_beta``), as ``log b`` beside f's
parameters in the same loop; ``b`` and the scale of f trade off exactly (``b Q`` is all the
likelihood sees, and Q is linear in f's output layer), so a fit that learns ``b`` pins f's
scale: it rescales f's output layer so that Q has unit root mean square deviation and moves
the factor into ``b`` (``rescale``), which leaves the likelihood unchanged. The tabular fit
(``fit_irl``, full batch or minibatch) does so after every update, by the spread that
update's forward pass measured (so f's scale trails 1 by the step's own change, and a fit
from f's nearly flat start leaves b low for its first few updates); the continuous fit
(``fit_irl_continuous``) once, at its end, over the training frames (after every update
its first rescales, from f's nearly flat start, leave b far below its optimum for Adam's
bounded steps on ``log b`` to climb back within the surgical fits' few hundred updates).
``b`` is then identified: the nats that one standard deviation of Q over (state, action)
pairs is worth.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from vrirl.backups import Backup, GeneralizedSoftmax, LogSumExp
from vrirl.checks import positive_float
from vrirl.equations import (
    boltzmann_log_prob,
    counts_nll,
    frequency_log_prob,
    reference_log_prob,
    softmax_counts_nll,
)

__all__ = [
    "MOTIONS",
    "Boltzmann",
    "MaxEnt",
    "MotionModel",
    "Reference",
    "bind",
    "counts_nll_of",
    "get_motion",
    "motion_backup",
]

MOTIONS = ("boltzmann", "maxent", "reference")
"""The motion models ``get_motion`` builds by name."""


@runtime_checkable
class MotionModel(Protocol):
    """The demonstrator's action model: ``log P(a | s)`` from action values ``q [..., A]``.

    ``backup`` is the backup the model implies for reading r out (eq. 8), or None to keep
    the ``VRModel``'s own. Any object with these two members works wherever a motion name
    does (``fit_irl(motion=...)``).

    Optional: ``softmax_beta``, a float b when ``log_prob(q)`` is exactly
    ``log_softmax(b q)`` (eq. 9); ``softmax_logits``, ``(b, log_pi0)`` when it is exactly
    ``log_softmax(b q + log_pi0)`` (b a float or a 0-d tensor that autograd reaches,
    ``log_pi0 [A]`` or None); the continuous fit then uses its fused, memory-bounded
    kernel (``vrirl.dynamics.factored_nll``) instead of materialising Q.
    ``bind(actions, n_actions)``: the model to fit with, given the training fold's taken
    actions (``Reference`` reads its ``pi0`` there; see ``bind``). ``learns_beta``: True
    when the model's ``log_beta`` parameter is fit with f (the fit then pins f's scale).
    """

    def log_prob(self, q: torch.Tensor) -> torch.Tensor: ...

    @property
    def backup(self) -> Backup | None: ...


def _check_beta(beta: float) -> float:
    return positive_float(beta, "beta", "number")


@dataclass(frozen=True)
class _Softmax:
    """``log P(a|s) = log_softmax_a(b q(s, a))`` (eq. 9) at a checked temperature b."""

    beta: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "beta", _check_beta(self.beta))

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        """``[..., A]`` log-probabilities of each action."""
        return boltzmann_log_prob(q, self.beta)

    @property
    def softmax_beta(self) -> float:
        """b: ``log_prob`` is ``log_softmax(b q)`` (eq. 9)."""
        return self.beta

    @property
    def softmax_logits(self) -> tuple[float, None]:
        """``(b, None)``: ``log_prob`` is ``log_softmax(b q)`` (eq. 9)."""
        return self.beta, None


@dataclass(frozen=True)
class Boltzmann(_Softmax):
    """Eq. 9: ``log P(a|s) = b q(s,a) - log sum_a' exp(b q(s,a'))``; ``beta`` is the seed's b."""

    @property
    def backup(self) -> Backup | None:
        """The backup this model implies for reading out r, or None to keep the model's."""
        return None


@dataclass(frozen=True)
class MaxEnt(_Softmax):
    """MaxEnt IRL's ``log P(a|s) = b (Q - V)`` with ``V = (1/b) logsumexp(b Q)``.

    With ``beta = 1`` (the usual MaxEnt) ``V`` is the LogSumExp backup; other temperatures
    use the generalized softmax at level ``b`` so that ``V`` stays the policy's own value.
    The likelihood is Boltzmann's; only the read-out of r differs.
    """

    @property
    def backup(self) -> Backup:
        """The soft backup that defines V (and so r = f - gamma V) under this model."""
        return LogSumExp() if self.beta == 1.0 else GeneralizedSoftmax(self.beta)


class Reference(torch.nn.Module):
    """``log P(a|s) = log pi0(a) + b Q(s,a) - log sum_a' pi0(a') exp(b Q(s,a'))``.

    Eq. 9 against the reference measure ``pi0`` (``vrirl.equations.reference_log_prob``).

    Args:
        beta: the (initial) inverse temperature b > 0.
        learn_beta: fit ``log b`` with f in the same loop (``b`` positive by construction);
            the fit then pins f's scale (module docstring), so b is identified.
        log_pi0: ``[A]`` the reference's log-probabilities; None (default) leaves it to the
            fit, which takes the training fold's action frequencies, add-one smoothed
            (``bind``): held-out pairs never enter ``pi0``.
    """

    def __init__(
        self, beta: float = 1.0, learn_beta: bool = False, log_pi0: torch.Tensor | None = None
    ) -> None:
        super().__init__()
        self.learns_beta = bool(learn_beta)
        self.log_beta = torch.nn.Parameter(
            torch.tensor(math.log(_check_beta(beta))), requires_grad=self.learns_beta
        )
        self.log_pi0: torch.Tensor | None
        pi0 = None if log_pi0 is None else torch.as_tensor(log_pi0, dtype=torch.float32)
        if pi0 is not None and (pi0.ndim != 1 or not bool(torch.isfinite(pi0).all())):
            raise ValueError(f"log_pi0: expected finite log-probabilities [A], got {pi0!r}")
        self.register_buffer("log_pi0", pi0)

    @classmethod
    def from_counts(
        cls, counts: torch.Tensor, beta: float = 1.0, learn_beta: bool = False
    ) -> Reference:
        """A model whose ``pi0`` is the add-one-smoothed frequencies of ``counts [A]``."""
        log_pi0 = frequency_log_prob(torch.as_tensor(counts)).float()
        return cls(beta, learn_beta, log_pi0)

    @property
    def beta(self) -> float:
        """b, the inverse temperature now."""
        return float(self.log_beta.detach().exp())

    def bind(
        self, actions: torch.Tensor, n_actions: int, weights: torch.Tensor | None = None
    ) -> Reference:
        """This model with ``pi0`` from the taken ``actions int [M]`` (each counted by its
        ``weights [M]`` where given, as the weighted likelihood counts it) when it has none
        yet: a new model at this one's b, so this one stays as it is. Else itself: a given
        ``pi0`` is kept, and the fit moves this object's b in place, as it moves the model's
        parameters (a second fit continues from the first's b)."""
        if self.log_pi0 is not None:
            return self
        w = None if weights is None else weights.reshape(-1).cpu().double()
        if w is not None and float(w.sum()) > 0:
            # In units of pairs (the weighted pairs' count): the add-one smoothing then
            # weighs as it does unweighted, and scaling every weight changes nothing.
            w = w * (int((w > 0).sum()) / float(w.sum()))
        counts = torch.bincount(actions.reshape(-1).cpu(), weights=w, minlength=int(n_actions))
        return Reference.from_counts(counts, self.beta, self.learns_beta)

    def log_prob(self, q: torch.Tensor) -> torch.Tensor:
        """``[..., A]`` log-probabilities of each action (autograd reaches ``log_beta``)."""
        if self.log_pi0 is None:
            raise ValueError(
                "Reference: no reference measure yet; a fit binds it to its training actions"
            )
        if q.shape[-1] != self.log_pi0.shape[0]:
            raise ValueError(f"q: {q.shape[-1]} actions, but pi0 has {self.log_pi0.shape[0]}")
        return reference_log_prob(q, self.log_beta.exp(), self.log_pi0)

    @property
    def softmax_logits(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(b, log pi0)``: ``log_prob`` is ``log_softmax(b q + log pi0)``, b a 0-d tensor
        that autograd reaches (``log_beta.exp()``); None before ``pi0`` is bound."""
        if self.log_pi0 is None:
            return None
        return self.log_beta.exp(), self.log_pi0

    @property
    def backup(self) -> Backup | None:
        """None: the model's own backup reads r out."""
        return None

    @torch.no_grad()
    def rescale(self, f_out: torch.nn.Linear, q_rms: float) -> None:
        """Divide f's output layer by ``q_rms`` (so Q's batch RMS deviation becomes 1) and
        multiply b by it: ``b Q``, and so the likelihood, is unchanged."""
        if not (math.isfinite(q_rms) and q_rms > 0):
            return
        f_out.weight.div_(q_rms)
        f_out.bias.div_(q_rms)
        self.log_beta.add_(math.log(q_rms))

    def extra_repr(self) -> str:
        n = None if self.log_pi0 is None else int(self.log_pi0.shape[0])
        return f"beta={self.beta:.6g}, learn_beta={self.learns_beta}, actions={n}"


def counts_nll_of(
    motion: MotionModel, q: torch.Tensor, counts: torch.Tensor, n: int | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 11 over counts under ``motion``, and the mean of Q: ``q, counts [B, A]`` ->
    ``(-(1/n) sum counts log P(a|s), q.mean())``, both ``[]`` and differentiable.

    A softmax model (``softmax_logits``) takes ``equations.softmax_counts_nll``'s
    closed-form backward; any other model composes ``log_prob`` with ``counts_nll``.
    """
    logits = getattr(motion, "softmax_logits", None)
    if logits is None:
        return counts_nll(motion.log_prob(q), counts, n), q.mean()
    if q.shape[-1] != counts.shape[-1]:
        raise ValueError(f"q: {q.shape[-1]} actions, but the counts have {counts.shape[-1]}")
    beta, log_pi0 = logits
    if log_pi0 is not None and log_pi0.shape[-1] != q.shape[-1]:
        raise ValueError(f"q: {q.shape[-1]} actions, but pi0 has {log_pi0.shape[-1]}")
    return softmax_counts_nll(q, counts, n, beta, log_pi0)


def bind(
    motion: MotionModel,
    actions: torch.Tensor,
    n_actions: int,
    weights: torch.Tensor | None = None,
) -> MotionModel:
    """The motion model a fit uses on its training fold's taken ``actions`` (with the
    pairs' ``weights``, where the fit has them): ``motion``'s own ``bind`` where it has one
    (``Reference`` reads ``pi0`` there; another model's ``bind(actions, n_actions)`` is
    given no weights), else ``motion``."""
    binder = getattr(motion, "bind", None)
    if binder is None:
        return motion
    if weights is not None and isinstance(motion, Reference):
        return motion.bind(actions, n_actions, weights)
    return binder(actions, n_actions)


def get_motion(spec: str | MotionModel, beta: float = 1.0) -> MotionModel:
    """A motion model from ``"boltzmann"``, ``"maxent"`` or ``"reference"`` (``Reference``,
    its ``pi0`` bound by the fit) at inverse temperature ``beta``, or ``spec`` itself when
    it already is one (its own temperature then counts)."""
    if isinstance(spec, str):
        name = spec.lower()
        if name == "boltzmann":
            return Boltzmann(beta)
        if name == "maxent":
            return MaxEnt(beta)
        if name == "reference":
            return Reference(beta)
    elif isinstance(spec, MotionModel) and not isinstance(spec, type):
        # A class passes the protocol's check (its members are there, unbound).
        return spec
    raise ValueError(
        "motion: expected 'boltzmann' or 'maxent' or 'reference' or a MotionModel "
        f"(log_prob and backup), got {spec!r}"
    )


@contextlib.contextmanager
def motion_backup(model: Any, motion: MotionModel) -> Iterator[None]:
    """Give ``model`` the backup ``motion`` implies (eq. 7's max, or MaxEnt's logsumexp)
    for the fit run inside; a fit refused there (``ValueError``: a hold-out, a checkpoint
    of another run) leaves the model's own backup as it was."""
    previous = model.backup
    if motion.backup is not None:
        model.backup = motion.backup
    try:
        yield
    except ValueError:
        model.backup = previous
        raise
