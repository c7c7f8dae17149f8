"""Measure time and peak RSS of one embedding-distance baseline at a given size.

    python -m safe_jax.baselines.memcheck --method knn_euclidean --n-train 200 --steps 520 --dim 2048 --n-eval 20

Run one method per process: peak RSS (``ru_maxrss``) is per process. Random features; the
train rollouts are 40% failures, all full length (the worst case for memory).
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np

from safe_jax.baselines import embedding as emb
from safe_jax.baselines.common import DEFAULT_CHUNK

METHODS = ("mahalanobis", "knn_euclidean", "knn_cosine")


def _rss_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--method", choices=METHODS, required=True)
    p.add_argument("--n-train", type=int, default=200)
    p.add_argument("--steps", type=int, default=520)
    p.add_argument("--dim", type=int, default=2048)
    p.add_argument("--n-eval", type=int, default=20)
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK)
    a = p.parse_args(argv)
    rng = np.random.default_rng(0)
    m_train, m_eval = a.n_train * a.steps, a.n_eval * a.steps
    train_x = rng.standard_normal((m_train, a.dim), dtype=np.float32)
    side = np.repeat((np.arange(a.n_train) % 5 < 2).astype(np.int32), a.steps)
    eval_x = rng.standard_normal((m_eval, a.dim), dtype=np.float32)
    rss_data = _rss_gib()
    t0 = time.perf_counter()
    if a.method == "mahalanobis":
        out = emb.mahalanobis_scores(train_x, side, eval_x, chunk=a.chunk)
    else:
        out = emb.knn_scores(train_x, side, eval_x, (1, 5, 10), metric=a.method.split("_")[1], chunk=a.chunk)
    secs = time.perf_counter() - t0
    res = {
        "method": a.method,
        "train_vectors": m_train,
        "eval_vectors": m_eval,
        "dim": a.dim,
        "chunk": a.chunk,
        "seconds": round(secs, 1),
        "eval_vectors_per_s": round(m_eval / secs, 1),
        "peak_rss_gib": round(_rss_gib(), 2),
        "rss_after_data_gib": round(rss_data, 2),
        "finite": bool(np.isfinite(out).all()),
    }
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    main()
