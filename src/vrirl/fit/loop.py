"""The one training loop: optimiser, schedule, history rows, early stopping, checkpoints.

Every fit in vrirl (tabular IRL and RL, single-process or sharded, continuous IRL, and the
seed's plain SGD) is an ``Objective`` handed to ``train``. The objective owns the maths of
one update (its loss and gradient); the loop owns everything around it, in this one place:

- the optimiser (``OPTIMIZERS``: Adam, SGD, L-BFGS with a closure, the K-FAC natural
  gradient, or Gauss-Newton on the objective's least-squares surrogate) and the warm-up
  and cosine decay of its rate;
- the history rows (``step``, ``loss``, the objective's own keys, ``holdout_loss``,
  ``evaluations``, ``seconds``, then ``eval_fn``'s keys; ``FitResult.record``);
- early stopping on the held-out loss, restoring the best parameters at the end, and on
  the objective's own convergence test (``Update.stop``);
- the exact shift of f's output bias that some objectives ask for after an update, and the
  exact rescaling of f's output layer into a learned inverse temperature (``Update.scale``);
- a motion model's own parameters (a learned ``log b``), optimised with f's;
- the checkpoint hook: the whole state every ``every`` steps and at the end, atomically,
  and resuming from it with the uninterrupted fit's result.
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch

from vrirl.checkpoint import (
    CheckpointError,
    load_checkpoint,
    rng_states,
    save_checkpoint,
    set_rng_states,
)
from vrirl.fit.gauss_newton import GaussNewton
from vrirl.fit.kfac import KFAC
from vrirl.parallel import all_reduce_max, current, same_on_every_rank
from vrirl.result import FitResult

__all__ = [
    "LBFGS_MAX_EVAL",
    "LR_MAX",
    "OPTIMIZERS",
    "Checkpoint",
    "DivergenceError",
    "EarlyStopping",
    "LoopConfig",
    "Objective",
    "Update",
    "check_finite",
    "checkpoint_agreed",
    "cosine",
    "train",
]

OPTIMIZERS: tuple[str, ...] = ("adam", "sgd", "lbfgs", "kfac", "gn")
"""The loop's optimisers: Adam; plain SGD (no momentum, the seed's); ``torch.optim.LBFGS``
with a strong-Wolfe line search, driven by a closure; ``vrirl.fit.kfac.KFAC``, the
Kronecker-factored natural gradient on the objective's own Fisher (``Objective.fisher``);
and ``vrirl.fit.gauss_newton.GaussNewton``, matrix-free Levenberg-Marquardt on the
objective's least-squares surrogate (``Objective.least_squares``)."""

LBFGS_MAX_EVAL = 1 + 25
"""Function evaluations of one L-BFGS step: its own, and at most 25 of its strong-Wolfe
line search (torch's default search length)."""

Row = dict[str, Any]
Callback = Callable[[Row], None]


@dataclass
class Update:
    """What one step of an objective hands back to the loop.

    Attributes:
        loss: the loss at the parameters the update's gradient was taken at, before the
            update (a detached tensor or a float; the history row's ``loss``).
        row: extra history fields of this step (e.g. RL's level ``k``, the epoch).
        shift: a constant the loop subtracts from f's output bias after the optimiser step
            (an exact move along the one direction, a constant in f, that the objective
            solves in closed form); None for none.
        value: the objective whose gradient was accumulated (the loss plus any penalty),
            which a line search compares; None when the gradient is no loss's (RL's
            preconditioned direction), which rules out L-BFGS.
        scale: the root mean square deviation of the update's Q; with a motion model that
            learns its b, the loop divides f's output layer by it and multiplies b by it
            (``vrirl.motion.Reference.rescale``: the likelihood is unchanged and f's scale
            pinned, so b is identified); None for none.
        stop: the objective's own convergence test passed at the current parameters: the
            loop records this step's row and ends the fit without moving them.
    """

    loss: torch.Tensor | float
    row: Row = field(default_factory=dict)
    # The rest by name: four optional numbers in a row are too easily passed in the wrong
    # order (a continuous fit once handed its Q spread to ``value``, so b went unpinned).
    _: KW_ONLY
    shift: torch.Tensor | float | None = None
    value: torch.Tensor | float | None = None
    scale: float | None = None
    stop: bool = False


class Objective(Protocol):
    """One fit's maths. The loop calls ``start`` once, then ``backward`` per update.

    An objective that K-FAC can precondition also has ``fisher()``: it backpropagates,
    with ``torch.autograd.grad`` (leaving ``.grad`` alone), a sampled loss whose gradient
    ``g`` has ``E[g g^T]`` equal to the objective's Fisher or Gauss-Newton matrix. One with
    ``fuses_fisher = True`` takes ``backward(step, fisher=True)`` instead on the steps that
    refresh K-FAC's factors: that sampled loss first, then the loss, on one forward pass.
    An objective that Gauss-Newton can step has ``least_squares()``: the last
    ``backward``'s ``vrirl.fit.gauss_newton.LeastSquares`` surrogate (its ``backward`` then
    need not fill ``.grad``).
    An objective whose loss at given parameters depends on the step has
    ``varies_with_step = True``: L-BFGS then does not carry an evaluation over from one
    step to the next.
    """

    def start(self) -> Update | None:
        """The step-0 history row's loss before any update; None for no step-0 row."""
        ...

    def backward(self, step: int) -> Update:
        """Accumulate update ``step``'s gradient (1-based) into the parameters' ``.grad``."""
        ...

    def holdout_loss(self) -> float | None:
        """The held-out loss now (no gradient); None when there is no held-out set."""
        ...


@dataclass(frozen=True)
class LoopConfig:
    """How ``train`` runs an objective.

    Attributes:
        steps: optimiser updates.
        lr: the initial learning rate.
        optimizer: one of ``OPTIMIZERS``: ``"adam"``, ``"sgd"`` (plain, no momentum: the
            seed's optimiser), ``"lbfgs"`` (one L-BFGS iteration with its strong-Wolfe line
            search per step), ``"kfac"`` (``vrirl.fit.kfac.KFAC``) or ``"gn"``
            (``vrirl.fit.gauss_newton.GaussNewton``; ``lr`` is its fraction of the step).
        weight_decay: the optimiser's L2 weight decay.
        betas: Adam's decay rates of its first and second moments (torch's defaults,
            ``(0.9, 0.999)``, unless a fit says otherwise).
        floor: the cosine schedule decays the rate to ``floor`` times its initial value
            over ``steps``; None keeps it constant.
        warmup: the rate rises linearly over the first ``warmup`` steps (0: none).
        eval_every: steps between history rows (the last step always has one).
        first_step_row: also record step 1 (RL's first row).
        tol: a held-out improvement counts when the loss is more than ``tol`` below the
            last one that counted (``EarlyStopping``).
        patience: evaluations without improvement before stopping.
    """

    steps: int
    lr: float
    optimizer: str = "adam"
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    floor: float | None = 0.1
    warmup: int = 0
    eval_every: int = 50
    first_step_row: bool = False
    tol: float = 1e-4
    patience: int = 10


def cosine(
    optimizer: torch.optim.Optimizer, steps: int, floor: float | None, warmup: int = 0
) -> Any:
    """Cosine decay from the initial rate to ``floor`` times it over ``steps`` updates
    (``floor`` None: constant), after a linear rise over the first ``warmup`` updates."""

    def factor(step: int) -> float:  # the factor of update step + 1
        rise = min((step + 1) / warmup, 1.0) if warmup > 0 else 1.0
        if floor is None:
            return rise
        t = min(step / max(steps, 1), 1.0)
        return rise * (floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * t)))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _cpu(params: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in params.items()}


class EarlyStopping:
    """The best held-out loss so far, its step and parameters, and the evaluations since."""

    def __init__(self, model: torch.nn.Module, tol: float, patience: int) -> None:
        self.tol, self.patience = tol, patience
        self.loss, self.step, self.params = math.inf, 0, copy.deepcopy(model.state_dict())
        self.bad = 0
        self.counted = math.inf  # the loss of the last improvement that counted

    def update(self, loss: float | None, step: int, model: torch.nn.Module) -> bool:
        """Count one evaluation; True when ``patience`` of them in a row did not improve.

        An improvement counts when the loss is more than ``tol`` below the last one that
        counted (so that small gains which add up to more than ``tol`` count, as with
        Keras's ``min_delta``); the parameters kept are those of the lowest loss, counted
        or not. Without a held-out set (``loss`` None) every evaluation counts as an
        improvement and the fit never stops early.
        """
        improved = True
        if loss is not None:
            improved = loss < self.counted - self.tol
            if improved:
                self.counted = loss
            if loss < self.loss:
                self.loss, self.step = loss, step
                self.params = copy.deepcopy(model.state_dict())
        self.bad = 0 if improved else self.bad + 1
        return loss is not None and self.bad >= self.patience

    def state(self) -> dict[str, Any]:
        return {
            "best_loss": self.loss,
            "best_step": self.step,
            "best_params": _cpu(self.params),
            "bad_evals": self.bad,
            "counted_loss": self.counted,
        }

    def load(self, state: dict[str, Any]) -> None:
        self.loss, self.step = state["best_loss"], state["best_step"]
        self.params, self.bad = state["best_params"], state["bad_evals"]
        # A checkpoint from before the counted loss was kept: its best was its reference.
        self.counted = state.get("counted_loss", self.loss)


def checkpoint_agreed(
    checkpoint: Any, every: int | None, resume: bool, shard: Any, device: torch.device | str
) -> bool:
    """Whether a fit writes a checkpoint (``checkpoint`` given). ``ValueError`` for
    ``resume`` or ``checkpoint_every`` without one, which would do nothing, and, for a
    sharded fit, where the ranks were not all given the same (``same_on_every_rank``):
    the checkpoint's fingerprints and the resume's step comparison are collectives."""
    given = {"checkpoint": checkpoint is not None, "resume": bool(resume)}
    given["checkpoint_every"] = every is not None
    if shard is not None:  # first, on every rank: a rank refused alone leaves the others
        same_on_every_rank(given, device)  # waiting in the fit's first collective
    for name in ("resume", "checkpoint_every"):
        if given[name] and checkpoint is None:
            raise ValueError(f"{name}: needs a checkpoint file to write or resume (checkpoint=)")
    return checkpoint is not None


@dataclass
class Checkpoint:
    """Where and how often a fit saves its whole state (``vrirl.checkpoint``).

    Attributes:
        path: the file; written atomically, by rank 0 only under ``torch.distributed``.
        kind: the fit's name (``"fit_irl"``, ``"fit_rl"``), checked on resume.
        config: everything the result depends on (arguments, model, data fingerprints);
            a resume refuses a file whose config differs.
        every: steps between checkpoints (the end is always saved).
        resume: continue from ``path`` when it exists.
    """

    path: str | os.PathLike[str]
    kind: str
    config: dict[str, Any]
    every: int
    resume: bool = False

    def load(self, device: torch.device | str = "cpu") -> dict[str, Any] | None:
        """The saved state when resuming from an existing file (checked), else None.

        Under ``torch.distributed`` every rank reads the file that rank 0 wrote, so all
        must find the same step: otherwise every rank raises ``CheckpointError`` (a rank
        that started afresh beside one that resumed would wait for it forever). ``device``
        carries that one comparison (the process group's device).
        """
        state, error = None, None
        try:  # any failure here waits for the comparison, so no rank skips it alone
            if self.resume and Path(self.path).is_file():
                state = load_checkpoint(Path(self.path), self.config, kind=self.kind)
                int(state["step"])
        except Exception as exc:  # raised again below, on this rank
            state, error = None, exc
        if self.resume and current().world_size > 1:
            step = _NO_FILE if state is None else int(state["step"])
            step = _UNUSABLE if error is not None else step
            low, high = all_reduce_max([-step, step], device)
            if -int(low) != int(high):
                raise CheckpointError(
                    f"checkpoint {self.path}: the ranks would resume from different points "
                    f"(one from {_found(-int(low))}, another from {_found(int(high))}); "
                    "every rank reads the file rank 0 writes, so it must be on a "
                    "filesystem they share"
                )
        if error is not None:
            raise error
        return state

    def save(self, state: dict[str, Any]) -> None:
        if current().is_main:
            save_checkpoint(Path(self.path), {"kind": self.kind, "config": self.config, **state})


# What a rank found at its checkpoint's path, in ``Checkpoint.load``'s comparison.
_NO_FILE, _UNUSABLE = -1, -2


def _found(step: int) -> str:
    return {_NO_FILE: "no file", _UNUSABLE: "a file it cannot use"}.get(step, f"step {step}")


LR_MAX = float(torch.finfo(torch.float32).max)
"""The largest learning rate a fit takes: float32's largest number. torch's optimisers
apply the rate to float32 parameters (SGD's ``add_(grad, alpha=-lr)``), and a rate past it
cannot be converted to float32 at all (a ``RuntimeError`` from deep in ``step``) where a
rate below it merely diverges (``DivergenceError``, with its advice)."""


def _optimizer(model: Any, cfg: LoopConfig) -> torch.optim.Optimizer:
    """``cfg.optimizer`` over ``model``'s trainable parameters (a ``VRModel``, or a
    ``ModuleDict`` of it and a motion model that learns its b).

    Every fit's optimiser is built here, so a rate past ``LR_MAX`` is refused here, for
    every optimiser alike (K-FAC's and Gauss-Newton's steps are clipped rather than
    overflow, but such a rate is no less a typo there).
    """
    if not cfg.lr <= LR_MAX:  # NaN fails it too
        raise ValueError(
            f"lr: expected a learning rate of at most {LR_MAX:.4g} (float32's largest "
            f"number), got {cfg.lr!r}"
        )
    params = [p for p in model.parameters() if p.requires_grad]
    if cfg.optimizer == "adam":
        # torch's fused kernel: one pass per parameter instead of a dozen foreach ops (about
        # 80 against 250 us a step for f's 4 700 parameters); the same update to round-off.
        fused = all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
        return torch.optim.Adam(
            params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay, fused=fused
        )
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "lbfgs":
        if cfg.weight_decay:
            raise ValueError("weight_decay: not supported by the lbfgs optimizer")
        # One iteration per loop step, so that rows, early stopping and checkpoints see
        # every iteration; the line search's evaluations are counted by the loop. torch
        # sizes the search by max_eval, whose default for max_iter=1 is 1: the search then
        # had no evaluation to spend, tried lr alone and took no step where it failed.
        return torch.optim.LBFGS(
            params, lr=cfg.lr, max_iter=1, max_eval=LBFGS_MAX_EVAL, line_search_fn="strong_wolfe"
        )
    if cfg.optimizer == "kfac":
        if not hasattr(model, "f_net"):  # K-FAC's factors are f's layers' alone
            raise ValueError("optimizer: kfac does not fit a learned b (use adam)")
        return KFAC(model.f_net, lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "gn":
        if not hasattr(model, "f_net") or cfg.weight_decay:  # its rows are f's alone
            raise ValueError("optimizer: gn fits f alone, without weight decay (use adam)")
        return GaussNewton(list(model.f_net.parameters()), lr=cfg.lr)
    raise ValueError(f"optimizer: expected one of {', '.join(OPTIMIZERS)}, got {cfg.optimizer!r}")


class DivergenceError(FloatingPointError):
    """A fit whose loss or gradient became NaN or infinite: it stops rather than go on.

    ``step`` is the update (1-based), ``quantity`` what went non-finite (``"loss"`` or
    ``"gradient of <parameter>"``) and ``value`` its first non-finite value.
    """

    def __init__(self, step: int, quantity: str, value: float) -> None:
        self.step, self.quantity, self.value = step, quantity, value
        super().__init__(
            f"the fit diverged at step {step}: the {quantity} became {value} (try a smaller "
            "learning rate or inverse temperature, or rescale the rewards or features)"
        )


def check_finite(step: int, loss: torch.Tensor | float, model: torch.nn.Module) -> None:
    """Raise ``DivergenceError`` when update ``step``'s loss or a parameter's gradient
    holds NaN or inf; one device synchronisation when all is finite.

    The quick test reads one sum per gradient: a NaN or inf element makes its sum
    non-finite, so a finite sum clears the whole tensor; only a non-finite one (or a
    finite sum that overflowed) looks at the elements."""
    grads = [(name, p.grad) for name, p in model.named_parameters() if p.grad is not None]
    first = torch.as_tensor(loss).detach().reshape(-1)
    sums = [first] + [g.sum().reshape(1).to(first) for _, g in grads]
    if bool(torch.isfinite(torch.cat(sums)).all()):
        return
    if not math.isfinite(float(loss)):
        raise DivergenceError(step, "loss", float(loss))
    for name, g in grads:
        bad = g[~torch.isfinite(g)]
        if bad.numel():
            raise DivergenceError(step, f"gradient of {name}", float(bad[0]))


class _Closure:
    """L-BFGS's closure: one evaluation of the objective (loss and gradient), counted.

    L-BFGS evaluates at the start of each iteration the point its previous line search
    accepted and already evaluated; the closure remembers that evaluation (the parameters,
    the value and the gradient) and hands it back instead of recomputing it.
    """

    def __init__(self, model: Any, objective: Objective) -> None:
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.objective, self.evaluations, self.step = objective, 0, 0
        # The latest evaluation, and the step's first (at the point the step started from).
        self.update: Update | None = None
        self.first: Update | None = None
        self._memo: tuple[torch.Tensor, list[torch.Tensor | None], float, Update] | None = None

    def _flat(self) -> torch.Tensor:
        return torch.cat([p.detach().reshape(-1) for p in self.params])

    def new_step(self, step: int) -> None:
        """Begin update ``step``: an objective that changes with the step (RL's softmax
        level follows its schedule) is not the one the remembered evaluation was of."""
        self.step, self.evaluations, self.first = step, 0, None
        if getattr(self.objective, "varies_with_step", False):
            self._memo = None

    def __call__(self) -> float:
        x = self._flat()
        if self._memo is not None and torch.equal(self._memo[0], x):
            _, grads, value, self.update = self._memo
            for p, g in zip(self.params, grads, strict=True):
                p.grad = None if g is None else g.clone()
            self.first = self.first or self.update
            return value
        for p in self.params:
            p.grad = None
        update = self.objective.backward(self.step)
        if update.value is None:
            raise ValueError("optimizer: lbfgs needs an objective with a loss (this fit's is not)")
        self.evaluations += 1
        value = float(update.value)
        grads = [None if p.grad is None else p.grad.detach().clone() for p in self.params]
        self._memo, self.update = (x, grads, value, update), update
        self.first = self.first or update
        return value

    def state(self) -> dict[str, Any] | None:
        """The remembered evaluation, for a checkpoint (a resumed fit then counts alike)."""
        if self._memo is None:
            return None
        x, grads, value, update = self._memo
        return {"x": x.cpu(), "grads": [None if g is None else g.cpu() for g in grads],
                "value": value, "loss": float(update.loss), "row": dict(update.row)}  # fmt: skip

    def load(self, state: dict[str, Any] | None) -> None:
        if state is None:
            return
        dev = self.params[0].device
        grads = [None if g is None else g.to(dev) for g in state["grads"]]
        update = Update(state["loss"], state["row"], value=state["value"])
        self._memo = (state["x"].to(dev), grads, state["value"], update)


def _lbfgs_step(step: int, opt: torch.optim.Optimizer, closure: _Closure, fitted: Any) -> Update:
    """One L-BFGS step, as many evaluations as its line search asks; the update's row is
    where the step started, as for every optimiser."""
    closure.new_step(step)
    opt.step(closure)
    # The accepted point, which the line search's last trial need not be: its own loss and
    # gradient for the check (the next step's first call reuses them).
    accepted = closure()
    assert closure.update is not None and closure.first is not None
    check_finite(step, accepted, fitted)
    return closure.first


def _gradient(
    step: int,
    opt: torch.optim.Optimizer,
    objective: Objective,
    fisher: Callable[[], None] | None,
    fitted: Any,
) -> Update:
    """The step's gradient into ``.grad`` (``objective.backward``), with K-FAC's sampled
    loss captured first where it refreshes its factors; checked finite."""
    opt.zero_grad(set_to_none=True)
    if isinstance(opt, KFAC) and opt.wants_factors():
        assert fisher is not None
        if getattr(objective, "fuses_fisher", False):
            with opt.capture():  # the sampled loss first, on the step's own forward
                update = objective.backward(step, fisher=True)
        else:
            with opt.capture():
                fisher()
            update = objective.backward(step)
    else:
        update = objective.backward(step)
    check_finite(step, update.loss, fitted)
    return update


def _move(opt: torch.optim.Optimizer, surrogate: Callable[[], Any] | None) -> int:
    """The optimiser's move from the gradient; the extra evaluations it took (Gauss-Newton's
    trial steps on its least-squares surrogate, none for the others)."""
    if isinstance(opt, GaussNewton):
        assert surrogate is not None
        opt.step(surrogate())
        return opt.trials
    opt.step()
    return 0


def _pin(update: Update, model: Any, learned: Any) -> None:
    """What the likelihood cannot see, pinned after the move: the constant in f (the
    update's ``shift`` off f's output bias) and, where b is learned, f's scale."""
    if update.shift is not None:  # only VR models ask for it: f's output bias
        with torch.no_grad():
            model.f_net.layers[-1].bias.sub_(update.shift)
    if update.scale is not None and getattr(learned, "learns_beta", False):
        # b and f's scale trade off exactly: pin f's, so that b is identified. The spread is
        # the one this update's forward pass measured, before its step, so f's scale trails
        # 1 by that step's change (at 1 where the fit stops moving).
        learned.rescale(model.f_net.layers[-1], float(update.scale))


def train(
    model: Any,
    objective: Objective,
    cfg: LoopConfig,
    *,
    eval_fn: Callable[[Any], Row] | None = None,
    callback: Callback | None = None,
    checkpoint: Checkpoint | None = None,
    generator: torch.Generator | None = None,
    motion: Any = None,
) -> FitResult:
    """Run ``objective`` for ``cfg.steps`` updates of ``model``'s parameters.

    Args:
        model: a ``VRModel``, updated in place; it ends with the parameters of the best
            held-out evaluation (the last step's without a held-out set).
        objective: the fit's maths (``Objective``).
        cfg: optimiser, schedule, rows and early stopping (``LoopConfig``).
        eval_fn: ``eval_fn(model) -> dict`` merged into each history row.
        callback: called with each history row (progress bars live here).
        checkpoint: where to save and resume (``Checkpoint``); None saves nothing.
        generator: the objective's random generator, saved and restored with the
            checkpoint so that a resumed fit draws what the uninterrupted one would.
        motion: the objective's motion model when it has parameters of its own (a
            ``torch.nn.Module`` such as ``vrirl.motion.Reference``): they are optimised,
            early-stopped and checkpointed with the model's; None otherwise.

    Returns:
        ``FitResult``.

    Raises:
        DivergenceError: the loss or a gradient became NaN or inf (``check_finite``, after
            each update's ``backward``, before the optimiser applies it; for L-BFGS, at the
            point its line search accepted): the step and the quantity.
    """
    own = isinstance(motion, torch.nn.Module) and any(p.requires_grad for p in motion.parameters())
    learned = motion if own else None
    # One module holding everything the optimiser moves: the best step restores both.
    fitted = model if learned is None else torch.nn.ModuleDict({"vr": model, "motion": learned})
    opt = _optimizer(fitted, cfg)
    scheduled = cfg.floor is not None or cfg.warmup > 0
    sched = cosine(opt, cfg.steps, cfg.floor, cfg.warmup) if scheduled else None
    fisher = getattr(objective, "fisher", None)
    if isinstance(opt, KFAC) and fisher is None:
        raise ValueError("optimizer: kfac needs an objective with a Fisher (this fit's has none)")
    surrogate = getattr(objective, "least_squares", None)
    if isinstance(opt, GaussNewton) and surrogate is None:
        raise ValueError("optimizer: gn needs a least-squares objective (this fit's is not)")
    closure = _Closure(fitted, objective) if isinstance(opt, torch.optim.LBFGS) else None
    result = FitResult(optimizer=cfg.optimizer)
    stopper = EarlyStopping(fitted, cfg.tol, cfg.patience)
    start, elapsed, evaluations = 1, 0.0, 0
    device = next(iter(fitted.parameters())).device
    state = checkpoint.load(device) if checkpoint is not None else None
    if state is not None:
        start, elapsed = _restore(state, fitted, opt, sched, generator, result, stopper)
        evaluations = int(state.get("evaluations", start - 1))
        if closure is not None:
            closure.load(state.get("closure"))
        if state["done"]:
            return result
    t0 = time.perf_counter() - elapsed

    def evaluate(step: int, update: Update) -> bool:
        row: Row = {"step": step, "loss": float(update.loss), **update.row}
        held = objective.holdout_loss()
        if held is not None:
            row["holdout_loss"] = held
        row["evaluations"] = evaluations
        row["seconds"] = time.perf_counter() - t0
        result.record(row, model, eval_fn, callback)
        return stopper.update(held, step, fitted)

    def capture(step: int, done: bool) -> dict[str, Any]:
        saved = _capture(step, done, fitted, opt, sched, generator, result, stopper, t0)
        memo = {} if closure is None else {"closure": closure.state()}
        return {**saved, "evaluations": evaluations, **memo}

    if start == 1:
        first = objective.start()
        if first is not None:
            evaluate(0, first)
    step = start - 1
    for step in range(start, cfg.steps + 1):
        if closure is not None:  # L-BFGS evaluates as often as its line search asks
            update = _lbfgs_step(step, opt, closure, fitted)
            used = closure.evaluations
        else:
            update = _gradient(step, opt, objective, fisher, fitted)
            evaluations += 1
            if update.stop:  # converged here: the row, and no further move
                evaluate(step, update)
                result.stopped_early = True
                step -= 1  # the updates taken: this step's was not
                break
            used = _move(opt, surrogate)
        evaluations += used
        if sched is not None:
            sched.step()
        _pin(update, model, learned)
        on_row = step % cfg.eval_every == 0 or step == cfg.steps
        if on_row or (cfg.first_step_row and step == 1):
            if evaluate(step, update):
                result.stopped_early = True
                break
        if checkpoint is not None and step % checkpoint.every == 0 and step < cfg.steps:
            checkpoint.save(capture(step, done=False))
    result.steps = step
    if stopper.loss < math.inf:
        fitted.load_state_dict(stopper.params)
        result.best_step = stopper.step
    else:
        result.best_step = step
    result.seconds = time.perf_counter() - t0
    if checkpoint is not None:
        checkpoint.save(capture(step, done=True))
    return result


def _capture(
    step: int,
    done: bool,
    model: Any,
    opt: torch.optim.Optimizer,
    sched: Any,
    gen: torch.Generator | None,
    result: FitResult,
    stopper: EarlyStopping,
    t0: float,
) -> dict[str, Any]:
    """The state a fit needs to continue after ``step`` (or, when ``done``, its result)."""
    return {
        "early_stopping": stopper.state(),
        "step": step,
        "done": done,
        "model": _cpu(model.state_dict()),
        "optimizer": opt.state_dict(),
        "scheduler": None if sched is None else sched.state_dict(),
        "rng": rng_states(gen),
        "history": copy.deepcopy(result.history),
        "seconds": time.perf_counter() - t0 if not done else result.seconds,
        "result": {
            "steps": result.steps,
            "stopped_early": result.stopped_early,
            "best_step": result.best_step,
        },
    }


def _restore(
    state: dict[str, Any],
    model: Any,
    opt: torch.optim.Optimizer,
    sched: Any,
    gen: torch.Generator | None,
    result: FitResult,
    stopper: EarlyStopping,
) -> tuple[int, float]:
    """Load what ``_capture`` saved; return the next step and the seconds already spent."""
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["optimizer"])
    if isinstance(opt, torch.optim.LBFGS):  # a file saved before max_eval was set
        for group in opt.param_groups:
            group["max_eval"] = LBFGS_MAX_EVAL
    if sched is not None:
        sched.load_state_dict(state["scheduler"])
    set_rng_states(state["rng"], gen)
    if "early_stopping" in state:
        stopper.load(state["early_stopping"])
    result.history = list(state["history"])
    if state["done"]:
        saved = state["result"]
        result.steps, result.best_step = saved["steps"], saved["best_step"]
        result.stopped_early, result.seconds = saved["stopped_early"], state["seconds"]
    return int(state["step"]) + 1, float(state["seconds"])
