"""``--baselines-as official``: the authors' code's baseline variants (docs/fidelity.md, "Baselines").

Each variant gets a reference value on a small hand-made input on which it differs from the
paper's variant, and the paper flavour (the default) is checked bit for bit against the scores
the code gave before the variants existed (``tests/data/baselines_paper_reference.npz``, written
by ``python tests/test_baselines_official.py`` at commit 3a19442).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from safe_jax.baselines import registry
from safe_jax.baselines.planted import planted_batch

REFERENCE = Path(__file__).parent / "data" / "baselines_paper_reference.npz"
# every baseline an official branch touches; the others keep one code path
CHANGED = ("max_prob", "avg_prob", "max_entropy", "avg_entropy", "action_var", "trans_var", "rot_var", "gripper_var",
           "pca_kmeans")


def _reference_batches():
    full = planted_batch(n_tasks=3, per_task=6, t_min=5, t_max=8, dim=12, n_tokens=5, n_samples=4, horizon=6,
                         stride=3, seed=3)
    train = full.subset(np.flatnonzero(full.task_ids < 2))
    evals = [full.subset(np.flatnonzero(full.task_ids == 2)), train]
    return train, evals


def paper_scores(opts: registry.BaselineOptions | None = None) -> dict[str, np.ndarray]:
    """``{baseline/config: [N_e, T] scores}`` of the :data:`CHANGED` baselines on a fixed input."""
    opts = opts or registry.BaselineOptions(kmeans_iters=10)
    train, evals = _reference_batches()
    out = {}
    for key in CHANGED:
        for cfg, per_split in registry.BY_KEY[key].score_grid(train, evals, opts):
            name = key + "".join(f"/{k}={v}" for k, v in sorted(cfg.items()))
            for i, s in enumerate(per_split):
                out[f"{name}/split{i}"] = np.asarray(s)
    return out


def test_paper_flavour_is_bit_identical_to_before():
    with np.load(REFERENCE) as ref:
        want = dict(ref)
    got = paper_scores()
    assert sorted(got) == sorted(want)
    for k in want:
        assert got[k].dtype == want[k].dtype, k
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)


if __name__ == "__main__":  # regenerate the reference (only from a commit whose paper flavour is the reference)
    np.savez(REFERENCE, **paper_scores())
    print(f"wrote {REFERENCE}")
