"""The settings of the surgical pipeline (``SurgicalConfig``) and their JSON form."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Any

from vrirl.datasets.jigsaws import FIELDS
from vrirl.surgical.state import StateSpec

__all__ = ["SurgicalConfig", "config_dict"]


@dataclass
class SurgicalConfig:
    """Settings of the surgical pipeline (defaults follow the paper where it gives them)."""

    manipulators: tuple[str, ...] = ("PSML", "PSMR")
    """Arms whose kinematics form the state (the paper: the two slave arms)."""
    fields: tuple[str, ...] = tuple(FIELDS)
    """Kinematics fields per arm (the paper: all 19, 38 numbers for two arms)."""
    n_actions: int = 256
    """Acceleration clusters (the paper: 10 000)."""
    gamma: float = 0.9
    """Discount of the VR function f = r + gamma V* (eq. 5)."""
    beta: float = 1.0
    """Inverse temperature b of the Boltzmann motion model (eq. 9)."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden widths of f."""
    activation: str = "tanh"
    """Hidden nonlinearity of f."""
    epochs: int = 20
    """Passes over the training frames."""
    batch_size: int = 128
    """Frames per update."""
    lr: float = 3e-3
    """Adam learning rate (cosine-decayed to a tenth)."""
    holdout: float = 0.0
    """Fraction of training trials held out for early stopping (0: fixed epochs)."""
    max_memory_mb: float = 1024.0
    """Memory bound of one update (MiB); sets the frames per chunk."""
    alarm_quantile: float = 0.01
    """An alarm fires where log P(a|x) is below this quantile of the training frames."""
    kmeans_batch: int = 4096
    """Mini-batch size of the k-means clustering."""
    seed: int = 0
    """Seeds k-means, the initialisation and the minibatches."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""

    def __post_init__(self) -> None:
        self.manipulators = tuple(self.manipulators)
        self.fields = tuple(self.fields)
        self.hidden = tuple(int(h) for h in self.hidden)
        for name in ("n_actions", "epochs", "batch_size", "kmeans_batch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if not 0.0 < self.alarm_quantile < 1.0:
            raise ValueError(
                f"alarm_quantile: expected a fraction in (0, 1), got {self.alarm_quantile!r}"
            )
        StateSpec(self.manipulators, self.fields)  # validates manipulators and fields

    @property
    def spec(self) -> StateSpec:
        """The state spec these settings select."""
        return StateSpec(self.manipulators, self.fields)


def config_dict(cfg: SurgicalConfig) -> dict[str, Any]:
    """The settings as plain JSON values (tuples as lists), as saved beside a model."""
    d = asdict(cfg)
    d["manipulators"] = list(cfg.manipulators)
    d["fields"] = list(cfg.fields)
    d["hidden"] = list(cfg.hidden)
    return json.loads(json.dumps(d))
