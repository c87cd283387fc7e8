"""The per-trial rationality ``beta_hat`` (``vrirl.equations.rationality_mle``)."""

from __future__ import annotations

import math

import pytest
import torch

from vrirl.equations import rationality_mle, rationality_nll


def _two_actions(n_best: int, n_worst: int, gap: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames with Q = [0, gap]: ``n_best`` take action 1, ``n_worst`` action 0."""
    n = n_best + n_worst
    q = torch.tensor([[0.0, gap]], dtype=torch.float64).expand(n, 2).clone()
    actions = torch.tensor([1] * n_best + [0] * n_worst)
    return q, actions


@pytest.mark.parametrize(("n_best", "n_worst", "gap"), [(3, 1, 1.0), (7, 3, 2.5), (9, 1, 0.1)])
def test_two_actions_closed_form(n_best, n_worst, gap):
    # P(best) = sigmoid(beta * gap), so the MLE sets it to the observed fraction p:
    # beta_hat = logit(p) / gap.
    q, actions = _two_actions(n_best, n_worst, gap)
    p = n_best / (n_best + n_worst)
    expected = math.log(p / (1 - p)) / gap
    assert rationality_mle(q, actions) == pytest.approx(expected, rel=1e-8)


def test_stationary_and_maximal_on_a_mixed_case():
    gen = torch.Generator().manual_seed(0)
    q = torch.randn(200, 5, generator=gen, dtype=torch.float64)
    # Actions drawn from the Boltzmann policy at beta = 1.7.
    actions = torch.multinomial(torch.softmax(1.7 * q, 1), 1, generator=gen).squeeze(1)
    beta = rationality_mle(q, actions)
    assert 0.5 < beta < 5.0
    nll, grad = rationality_nll(q, actions, beta)
    assert abs(grad) < 1e-6
    for other in (beta - 0.01, beta + 0.01):
        assert rationality_nll(q, actions, other)[0] >= nll


def test_float32_and_unequal_rows():
    # A per-row offset changes no softmax, so it must not change beta_hat.
    gen = torch.Generator().manual_seed(1)
    q = torch.randn(50, 4, generator=gen)
    actions = torch.multinomial(torch.softmax(0.8 * q, 1), 1, generator=gen).squeeze(1)
    shifted = q + 100.0 * torch.randn(50, 1, generator=gen)
    assert rationality_mle(shifted, actions) == pytest.approx(rationality_mle(q, actions), 1e-5)


def test_zero_when_no_better_than_uniform():
    # Symmetric: the worst-valued action taken as often as the best.
    q, actions = _two_actions(5, 5)
    assert rationality_mle(q, actions) == 0.0
    # Worse than uniform: the likelihood falls from beta = 0, so beta_hat stays at 0.
    q, actions = _two_actions(2, 8)
    assert rationality_mle(q, actions) == 0.0


def test_cap_for_deterministic_data():
    # Always the best action: the likelihood rises without bound, so beta_hat is the cap.
    q, actions = _two_actions(10, 0)
    assert rationality_mle(q, actions) == 1e3
    assert rationality_mle(q, actions, beta_max=50.0) == 50.0


def test_undefined_without_information():
    assert math.isnan(rationality_mle(torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)))
    assert math.isnan(rationality_mle(torch.ones(4, 3), torch.tensor([0, 1, 2, 0])))


def test_rationality_works_on_blocks_of_rows_and_gives_the_whole_arrays_answer(monkeypatch):
    """A trial's Q at the paper's 10^4 actions is hundreds of MB, and the Newton steps
    held about six float64 copies of the whole of it: scoring a 3 000-frame trial grew the
    process by 1.7 GB with max_memory_mb=64. Blocks of rows give the same beta_hat, and no
    working array is larger than a block."""
    import vrirl.equations as eq

    gen = torch.Generator().manual_seed(3)
    q = torch.randn(1000, 37, generator=gen)  # float32, as a network computes it
    actions = torch.distributions.Categorical(logits=2.0 * q).sample()
    log_pi0 = torch.log_softmax(torch.randn(37, generator=gen, dtype=torch.float64), 0)
    whole = [rationality_mle(q, actions), rationality_mle(q, actions, log_pi0=log_pi0)]
    rows_seen: list[int] = []
    real = eq.reference_log_prob

    def spy(qb, beta, prior):
        rows_seen.append(qb.shape[0])
        return real(qb, beta, prior)

    monkeypatch.setattr(eq, "_RATIONALITY_BLOCK_BYTES", 8 * 37 * 64)  # 64 rows a block
    monkeypatch.setattr(eq, "reference_log_prob", spy)
    blocked = [rationality_mle(q, actions), rationality_mle(q, actions, log_pi0=log_pi0)]
    assert max(rows_seen) == 64 and min(rows_seen) == 1000 - 15 * 64
    assert blocked == pytest.approx(whole, rel=1e-9)
    assert whole[0] == pytest.approx(2.0, rel=0.15)
    assert math.isnan(rationality_mle(torch.zeros(200, 5), torch.zeros(200, dtype=torch.int64)))
