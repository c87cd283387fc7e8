"""Fitting the VR function: one training loop and the objectives it runs.

- ``loop``: the loop (optimiser, schedule, history rows, early stopping, checkpoints);
- ``irl``: tabular IRL by maximum likelihood (Algorithm 2), ``fit_irl``;
- ``rl``: tabular RL by least squares (Algorithm 1), ``fit_rl``, ``rl_backward``;
- ``continuous``: IRL over state vectors, chunked over frames, ``fit_irl_continuous``;
- ``sharded``: the IRL and RL objectives over one rank's states (``torch.distributed``);
- ``sgd``: the seed's plain minibatch SGD for both algorithms (``sgd_irl``, ``sgd_rl``);
- ``mixture``: several intentions, a mixture of VR functions by EM, ``fit_irl_mixture``,
  and the number of intentions by held-out likelihood, ``select_intentions``.

Every fit continues from the model's parameters and updates it in place.
"""

from __future__ import annotations

from vrirl.equations import neumann_terms
from vrirl.fit.continuous import fit_irl_continuous
from vrirl.fit.irl import (  # noqa: F401  (_nll: the first release's name)
    IRL_OUT_SCALE,
    IRL_STEPS,
    _nll,
    fit_irl,
)
from vrirl.fit.loop import LoopConfig, Objective, Update, train
from vrirl.fit.mixture import IntentionSelection, MixtureResult, fit_irl_mixture, select_intentions
from vrirl.fit.rl import (  # noqa: F401
    RL_GN_STEPS,
    RL_LR,
    RL_STEPS,
    _neumann,
    fit_rl,
    k_schedule,
    rl_backward,
)
from vrirl.fit.sgd import sgd_irl, sgd_rl

__all__ = [
    "IRL_OUT_SCALE",
    "IRL_STEPS",
    "RL_GN_STEPS",
    "RL_LR",
    "RL_STEPS",
    "IntentionSelection",
    "LoopConfig",
    "MixtureResult",
    "Objective",
    "Update",
    "fit_irl",
    "fit_irl_continuous",
    "fit_irl_mixture",
    "fit_rl",
    "k_schedule",
    "neumann_terms",
    "rl_backward",
    "select_intentions",
    "sgd_irl",
    "sgd_rl",
    "train",
]
