"""k-means: scikit-learn's k-means++, under the process's one thread setting.

Two parts of the library cluster: the surgical action vocabulary (``MiniBatchKMeans``, up
to the paper's 10 000 centroids over a task's frames) and the mixture's first start
(``KMeans`` on each trajectory's score). Both run through ``kmeans`` here, so the seed, the
thread bound and the import are handled once.
"""

from __future__ import annotations

import importlib
import warnings
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from vrirl.checks import positive_int, seed_number

__all__ = ["kmeans"]

# scikit-learn's random_state is a 32-bit seed.
_SEED_RANGE = 2**32


def kmeans(
    x: np.ndarray,
    n_clusters: int,
    seed: int = 0,
    *,
    n_init: int,
    batch_size: int | None = None,
    empty_ok: bool = False,
    **options: Any,
) -> Any:
    """scikit-learn's k-means++ fitted on ``x [n, d]``: the fitted estimator (its
    ``labels_ [n]``, ``cluster_centers_ [n_clusters, d]``, ``inertia_``).

    ``KMeans`` (Lloyd's iterations, the best of ``n_init`` seedings by inertia), or
    ``MiniBatchKMeans`` with ``batch_size``; ``options`` go to the estimator. ``seed``
    (an integer >= 0) is its ``random_state``, modulo 2^32. It runs with as many BLAS /
    OpenMP threads as torch's intra-op pool (``--threads``), so that one setting bounds the
    process: with more threads than free cores, k-means++'s small products wait on
    descheduled threads (about 20x slower on 2 busy cores). ``empty_ok``: fewer distinct
    points than clusters leaves some empty without scikit-learn's ``ConvergenceWarning``
    (for a caller that handles an empty cluster).
    """
    # Imported on first use: importing the package (every command line's settings do)
    # must not pay for scikit-learn.
    cluster = importlib.import_module("sklearn.cluster")
    kind = cluster.KMeans if batch_size is None else cluster.MiniBatchKMeans
    extra = {} if batch_size is None else {"batch_size": positive_int(batch_size, "batch_size")}
    estimator = kind(
        n_clusters=positive_int(n_clusters, "n_clusters"),
        n_init=positive_int(n_init, "n_init"),
        random_state=seed_number(seed) % _SEED_RANGE,
        **extra,
        **options,
    )
    with threadpool_limits(limits=torch.get_num_threads()), warnings.catch_warnings():
        if empty_ok:
            converge = importlib.import_module("sklearn.exceptions").ConvergenceWarning
            warnings.simplefilter("ignore", converge)
        estimator.fit(np.asarray(x, dtype=np.float64))
    return estimator
