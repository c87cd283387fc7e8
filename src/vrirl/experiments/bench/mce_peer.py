"""imitation's MCE IRL as a peer of the benchmark: ``MCEIRL`` on a seals tabular model
environment, traced at every step like the in-house fits.

Needs imitation and seals (``pip install "vrirl[peers]"``); ``peer_comparison`` imports
this module when the peers part runs, and importing it without them raises the one-line
error that names the extra.

What runs is imitation's own algorithm (``MCEIRL._train_step``: the finite-horizon soft
backward pass ``mce_partition_fh`` and forward visitation pass ``mce_occupancy_measures``
on the dense ``[S, A, S]`` ``transition_matrix``, then one optimiser step on
``(D_pi - D_demo) . r``) with imitation's own reward network (``BasicRewardNet``) on the
observations the environment carries. The loop is ``MCEIRL.train``'s without its
termination tests and logging, so that Pearson can be read after every step; the steps
are the same calls. imitation's step plans with ``mce_partition_fh`` at its default
discount 1 (``mce_occupancy_measures`` is not handed ``discount`` for the backward pass),
so MCE IRL's soft policy is finite-horizon and undiscounted while both occupancy measures
are discounted by ``discount``; and ``mce_occupancy_measures`` counts the state after the
last action, whose reward ``mce_partition_fh`` never pays, so its step ``D_demo - D_pi``
differs from the gradient of its own trajectory likelihood by exactly the last step's
visitation difference (by up to 0.16 per state on a 4-step model, where vrirl's
visitation difference equals autograd's gradient of that likelihood to 1e-16). That is
imitation's algorithm as it ships, and it runs here unchanged.

The demonstrations reach ``MCEIRL`` as the discounted state occupancy measure it would
compute from imitation ``Trajectory`` objects (``demo_occupancy``, the same numbers): on the
7-cell grid, 200 000 ``Trajectory`` objects took 11 s and 0.3 GiB to build and
``MCEIRL`` a Python loop over their 2.2 million observations for every configuration, all
set-up that no fit's time counts.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from vrirl.baselines.maxent import empirical_visitation, start_distribution
from vrirl.experiments.bench.config import Row
from vrirl.experiments.bench.tracing import Trace, Tracer
from vrirl.extras import require
from vrirl.fit.loop import DivergenceError

_WHAT = "vrirl bench's MCE IRL peer"
mce_irl = require("imitation.algorithms.mce_irl", _WHAT, extra="peers")
reward_nets = require("imitation.rewards.reward_nets", _WHAT, extra="peers")
imit_logger = require("imitation.util.logger", _WHAT, extra="peers")

__all__ = ["ScaledBasicRewardNet", "demo_occupancy", "fit_mce_irl"]


def demo_occupancy(states: torch.Tensor, n_states: int, discount: float) -> np.ndarray:
    """imitation's discounted state occupancy measure of trajectories ``states [n, L+1]``:
    ``D(s) = (1/n) sum_i sum_{t=0}^{L} discount^t [s^i_t = s]``, float64 ``[S]``.

    What ``MCEIRL._set_demo_from_trajectories`` computes from ``Trajectory`` objects (it
    counts every observation, the start state included, and no episode ends early), here
    from the start states' distribution and ``empirical_visitation`` of the arrivals:
    ``D = D_0 + discount * mu_D``.
    """
    start = start_distribution(states[:, 0], n_states, torch.float64)
    arrivals = empirical_visitation(states, n_states, gamma=discount, dtype=torch.float64)
    return (start + discount * arrivals).numpy()


class ScaledBasicRewardNet(reward_nets.BasicRewardNet):
    """imitation's ``BasicRewardNet`` on the state's observation alone, times a fixed
    temperature: ``r(s) = scale * MLP(obs(s))``.

    As for Deep MaxEnt (``ScaledDeepMaxEntIRL``): MCE IRL's soft policy has temperature 1
    and the demonstrator acts by ``softmax(beta Q*)``, so ``scale = beta`` puts that factor
    outside the network; ``scale = 1`` leaves it to learn. ``hidden`` are the MLP's widths
    (imitation's ReLU activations).
    """

    def __init__(
        self, observation_space: Any, action_space: Any, hidden: Sequence[int], scale: float
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            use_state=True,
            use_action=False,
            use_next_state=False,
            use_done=False,
            hid_sizes=tuple(hidden),
        )
        self.scale = float(scale)

    def forward(self, state: Any, action: Any, next_state: Any, done: Any) -> torch.Tensor:
        """``[B]`` rewards of a batch of observations ``state [B, d]``."""
        return self.scale * super().forward(state, action, next_state, done)


class _Reward:
    """``reward() [S]`` of the net on every state's observation, for ``Tracer.eval_fn``;
    ``step`` is the update that made it (0: the start), for ``DivergenceError``."""

    def __init__(self, net: ScaledBasicRewardNet, obs: torch.Tensor) -> None:
        self.net, self.obs, self.step = net, obs, 0

    def reward(self) -> torch.Tensor:
        with torch.no_grad():
            r = mce_irl.squeeze_r(self.net(self.obs, None, None, None))
        # imitation's loop has no divergence check of its own: a rate too large makes the
        # reward NaN or inf, which the in-house fits' ``check_finite`` would stop as a
        # ``DivergenceError``; so this fit stops alike, before Pearson refuses it.
        bad = r[~torch.isfinite(r)]
        if bad.numel():
            raise DivergenceError(self.step, "MCE IRL reward", float(bad[0]))
        return r


def fit_mce_irl(
    env: Any,
    trajectories: Sequence[Any] | np.ndarray,
    true_r: torch.Tensor,
    *,
    hidden: Sequence[int],
    lr: float,
    scale: float,
    steps: int,
    discount: float,
    seed: int = 0,
    on_row: Callable[[Row], None] | None = None,
) -> tuple[Row, torch.Tensor, Trace]:
    """``steps`` MCE IRL updates (Adam at ``lr``), Pearson of ``r [S]`` traced after each.

    Args:
        env: a seals ``TabularModelPOMDP`` (``vrirl.interop.to_seals``) whose horizon is
            the demonstrations' length.
        trajectories: imitation ``Trajectory`` objects (``vrirl.interop.to_imitation``),
            which MCEIRL turns into its discounted state occupancy measure itself, or that
            measure, float64 ``[S]`` (``demo_occupancy``).
        true_r: ``[S]``, the reward Pearson is measured against.
        hidden, scale: of ``ScaledBasicRewardNet``.
        discount: MCEIRL's ``discount`` (the problem's gamma).

    Returns:
        ``(row, r [S] after the last step, trace)``; the trace's seconds are fit time alone
        (the Pearson evaluations subtracted).

    Raises:
        DivergenceError: the reward became NaN or inf (a learning rate too large).
    """
    torch.manual_seed(seed)
    net = ScaledBasicRewardNet(env.observation_space, env.action_space, hidden, scale)
    obs = torch.as_tensor(env.observation_matrix, dtype=net.dtype, device=net.device)
    reward = _Reward(net, obs)
    with tempfile.TemporaryDirectory() as logs:
        algo = mce_irl.MCEIRL(
            trajectories,
            env,
            net,
            rng=np.random.default_rng(seed),
            optimizer_kwargs={"lr": lr},
            discount=discount,
            log_interval=None,
            custom_logger=imit_logger.configure(logs, format_strs=[]),
        )
        tracer = Tracer(true_r, on_row)
        t0 = time.perf_counter()
        net.train()
        for step in range(steps + 1):
            row: Row = {"step": step}
            if step:  # step 0: the starting parameters, as the in-house fits' first row
                _, visitations = algo._train_step(obs)
                reward.step = step
                row["linf_delta"] = float(np.max(np.abs(algo.demo_state_om - visitations)))
            row["seconds"] = time.perf_counter() - t0
            row.update(tracer.eval_fn(reward))
            tracer.callback(row)
        call_seconds = time.perf_counter() - t0
    row = {
        "method": "MCE IRL (imitation)",
        "config": {
            "lr": lr,
            "scale": scale,
            "steps": steps,
            "hidden": list(hidden),
            "activation": "relu",  # imitation's BasicRewardNet
        },
        "fit_call_seconds": call_seconds - tracer.overhead,
    }
    return row, reward.reward().detach().double().cpu(), tracer.trace
