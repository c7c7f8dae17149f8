"""The learned OOD baselines' two backbones: the paper's MLPs over the VLA feature (unchanged,
bit for bit) and the authors' 1-D temporal U-Nets over the action chunk, conditioned on the
feature (``--baselines-as official``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

REFERENCE = Path(__file__).parent / "data" / "learned_ood_paper_reference.npz"
# the settings the reference was captured with (small, so the check runs in seconds)
REF_LRS = (1e-3, 1e-4)
REF_CFG = {"hidden": 16, "rnd_out": 8, "steps": 30, "batch_size": 32, "seed": 3}


def reference_inputs():
    """A fixed (train features, train side, eval features) triple for the bit-identity check."""
    rng = np.random.default_rng(1234)
    train_x = rng.normal(size=(120, 6)).astype(np.float32) * np.arange(1, 7, dtype=np.float32)
    train_side = (rng.random(120) < 0.4).astype(np.int32)
    eval_x = rng.normal(size=(50, 6)).astype(np.float32)
    return train_x, train_side, eval_x


def test_paper_flavour_is_bit_identical_to_the_mlp_reference():
    """The default (paper) backbone: scores and training losses equal, bit for bit, what the MLP code
    gave before the U-Net variant was added (captured from commit 44ab312's learned_ood.py)."""
    from safe_jax.baselines import learned_ood as ood

    want = np.load(REFERENCE)
    tx, ts, ex = reference_inputs()
    for m in ood.METHODS:
        s, losses = ood.learned_ood_scores(m, tx, ts, ex, REF_LRS, ood.OODConfig(**REF_CFG), chunk=16,
                                           return_losses=True)
        np.testing.assert_array_equal(np.asarray(s), want[f"{m}_scores"])
        np.testing.assert_array_equal(np.asarray(losses), want[f"{m}_losses"])
