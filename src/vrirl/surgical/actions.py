"""The action set: per-frame accelerations standardised and clustered by mini-batch k-means.

The frames of the trials given (``fit_action_space``; which trials is the evaluation's
choice, ``JigsawsConfig.vocabulary``: by default each model's own training trials, and
no skill label is used: the paper builds its dynamics from unlabelled data) are
standardised by their own mean and deviation and clustered into ``n_actions`` centroids;
a frame's action is its nearest centroid (a tie goes to the lower index).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from vrirl.checks import positive_int
from vrirl.clustering import kmeans
from vrirl.parallel import current

__all__ = ["ActionSpace", "fit_action_space"]


@dataclass
class ActionSpace:
    """Acceleration clusters: ``centroids [A, m]`` in units standardised by ``mean, std [m]``.

    ``accelerations`` gives the centroids in physical units (m/s^2 and rad/s^2).
    """

    mean: np.ndarray
    std: np.ndarray
    centroids: np.ndarray

    @property
    def n_actions(self) -> int:
        """A, the number of actions."""
        return int(self.centroids.shape[0])

    @property
    def accelerations(self) -> np.ndarray:
        """The centroids in physical units, ``float64 [A, m]``."""
        return self.centroids * self.std + self.mean

    def standardise(self, acc: np.ndarray) -> np.ndarray:
        """Accelerations ``[N, m]`` in the clustering's standardised units."""
        return (np.asarray(acc, dtype=np.float64) - self.mean) / self.std

    def assign(self, acc: np.ndarray, batch: int = 8192) -> np.ndarray:
        """The nearest centroid of each acceleration ``[N, m]`` -> ``int64 [N]`` (in
        standardised units; a frame equally near two goes to the lower index)."""
        z = torch.as_tensor(self.standardise(acc), dtype=torch.float64)
        cent = torch.as_tensor(self.centroids, dtype=torch.float64)
        out = [torch.cdist(z[i : i + batch], cent).argmin(1) for i in range(0, len(z), batch)]
        return torch.cat(out).numpy() if out else np.zeros(0, dtype=np.int64)


def fit_action_space(
    accelerations: Sequence[np.ndarray],
    n_actions: int = 256,
    seed: int = 0,
    batch_size: int = 4096,
) -> ActionSpace:
    """Standardise accelerations and cluster them into ``n_actions`` centroids.

    ``accelerations``: one ``[T_i - 1, m]`` array per trial (all trials, unlabelled).
    Uses scikit-learn's ``MiniBatchKMeans`` (``random_state=seed``), which scales to the
    paper's 10 000 clusters over a task's ~60 000 frames. Under a ``torch.distributed``
    process group of several ranks (all passing the same accelerations) rank 0 clusters and
    broadcasts its centroids, so every rank has the same action space.
    """
    n_actions = positive_int(n_actions, "n_actions")
    arrays = [np.asarray(a, dtype=np.float64) for a in accelerations]
    if not arrays:
        raise ValueError("accelerations: expected at least one trial's [T - 1, m] array, got none")
    acc = np.concatenate(arrays)
    if acc.shape[0] < n_actions:
        raise ValueError(
            f"n_actions: {n_actions} clusters need at least as many frames, got {acc.shape[0]}"
        )
    mean = acc.mean(0)
    std = acc.std(0)
    std = np.where(std > 0, std, 1.0)
    z = (acc - mean) / std
    return ActionSpace(mean=mean, std=std, centroids=_rank0_kmeans(z, n_actions, seed, batch_size))


def _rank0_kmeans(z: np.ndarray, n_actions: int, seed: int, batch_size: int) -> np.ndarray:
    """``n_actions`` centroids ``[A, m]`` of the standardised ``z [N, m]``, clustered on
    rank 0 and broadcast to the other ranks of an active process group."""
    info = current()
    centroids = np.zeros((int(n_actions), z.shape[1]), dtype=np.float64)
    if info.is_main:
        km = kmeans(z, n_actions, seed, n_init=3, batch_size=batch_size, max_no_improvement=20)
        centroids = km.cluster_centers_.astype(np.float64)
    if info.active:
        # The seed alone need not give equal clusters on every rank (threaded reductions
        # round differently), and the other ranks would only repeat rank 0's work.
        dev = torch.device("cuda", torch.cuda.current_device()) if info.backend == "nccl" else None
        cent = torch.as_tensor(centroids, device=dev or "cpu")
        dist.broadcast(cent, 0)
        centroids = cent.cpu().numpy()
    return centroids
