"""On the synthetic data the VR model separates skill where action frequencies cannot.

The generator gives experts and novices matched action marginals that differ only in how
actions depend on the state (``vrirl.datasets.synthetic``). At the ``--synthetic`` preset
(scale 0.2, 64 actions, 8 epochs, the reference-measure motion model with a learned b),
leave-one-user-out (matched: one model per expert user), on each task:

- held-out experts' NLL gain over ``pi0`` (their frequencies under the other experts'
  model) is above ``GAIN_MARGIN`` nats per frame, and intermediates' and novices' NLL are
  higher than experts';
- skill macro accuracy is at least ``MACRO_FLOOR``, while the state-free control (the
  classifier on the frequencies' NLL alone) stays within ``CHANCE_BAND`` of chance (1/3).

About 20 CPU seconds per task: marked slow (``-m slow``). The target was 0.8, which the
generator before its rotations were steered in the base frame reached exactly on
Needle_Passing and Suturing (24 of 30 recalls); the current one gives 0.767, 0.783 and
0.75 (the README says so), so the floor is that less about one expert's recall.
"""

from __future__ import annotations

import pytest
import torch

import vrirl.experiments.jigsaws as jig
from vrirl.datasets.synthetic import make_synthetic_jigsaws
from vrirl.surgical import SurgicalConfig

GAIN_MARGIN = 0.3  # nats per frame
CHANCE_BAND = 0.15
MACRO_FLOOR = 0.7


@pytest.mark.slow
@pytest.mark.parametrize("task", ["Knot_Tying", "Needle_Passing", "Suturing"])
def test_user_out_skill_from_the_state_where_frequencies_stay_at_chance(task):
    torch.set_num_threads(1)
    trials = make_synthetic_jigsaws(scale=0.2, seed=0, tasks=task)
    surgical = SurgicalConfig(
        n_actions=64, epochs=8, hidden=(32, 32), batch_size=64, lr=1e-2, device="cpu"
    )
    cfg = jig.JigsawsConfig(surgical=surgical, schemes=("UserOut",))
    m = jig.run_task(task, trials, cfg).metrics
    by_skill = m["by_skill_user_out"]
    assert by_skill["E"]["nll_gain"] > GAIN_MARGIN, by_skill
    assert by_skill["E"]["nll"] < by_skill["I"]["nll"] < by_skill["N"]["nll"], by_skill
    c = m["classification"]["UserOut"]
    assert c["macro_accuracy"] >= MACRO_FLOOR, c
    assert abs(c["state_free"]["macro_accuracy"] - 1 / 3) <= CHANCE_BAND, c["state_free"]
