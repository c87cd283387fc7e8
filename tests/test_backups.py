"""Backups: hand values, limits, and the string forms."""

from __future__ import annotations

import math

import pytest
import torch

from vrirl import GeneralizedSoftmax, LogSumExp, Max, get_backup

Q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])


def test_max_and_logsumexp_hand_values():
    assert Max()(Q).tolist() == [3.0, 0.0]
    expected = [math.log(math.e + math.e**2 + math.e**3), math.log(3.0)]
    assert LogSumExp()(Q).tolist() == pytest.approx(expected, rel=1e-6)


def test_generalized_softmax_bounds_and_limit():
    for k in (1.0, 10.0, 100.0):
        v = GeneralizedSoftmax(k)(Q)
        # max <= v <= max + log(A) / k
        assert torch.all(v >= Q.amax(-1) - 1e-6)
        assert torch.all(v <= Q.amax(-1) + math.log(3) / k + 1e-6)
    assert GeneralizedSoftmax(1.0)(Q).tolist() == pytest.approx(LogSumExp()(Q).tolist())
    assert GeneralizedSoftmax(1e4)(Q).tolist() == pytest.approx([3.0, 0.0], abs=2e-4)


def test_get_backup_accepts_strings_and_objects_and_refuses_others():
    assert isinstance(get_backup("max"), Max)
    assert isinstance(get_backup("LogSumExp"), LogSumExp)
    gs = GeneralizedSoftmax(5)
    assert get_backup(gs) is gs
    with pytest.raises(ValueError, match="backup: expected"):
        get_backup("softmax")
    with pytest.raises(ValueError, match="k: expected"):
        GeneralizedSoftmax(0)
