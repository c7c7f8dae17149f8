"""The learned OOD baselines' two backbones: the paper's MLPs over the VLA feature (unchanged,
bit for bit) and the authors' 1-D temporal U-Nets over the action chunk, conditioned on the
feature (``--baselines-as official``)."""

from __future__ import annotations

from pathlib import Path

from flax import nnx
import jax
import numpy as np
import pytest

from safe_jax.baselines import learned_ood as ood
from safe_jax.baselines.unet1d import ConditionalUNet1D
from safe_jax.metrics import roc_auc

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
    want = np.load(REFERENCE)
    tx, ts, ex = reference_inputs()
    for m in ood.METHODS:
        s, losses = ood.learned_ood_scores(m, tx, ts, ex, REF_LRS, ood.OODConfig(**REF_CFG), chunk=16,
                                           return_losses=True)
        np.testing.assert_array_equal(np.asarray(s), want[f"{m}_scores"])
        np.testing.assert_array_equal(np.asarray(losses), want[f"{m}_losses"])


# ----------------------------------------------------------------------------- the U-Net


def test_unet_shapes_and_conditioning():
    """Chunk-shaped output for even and odd horizons (the down/up path crops, never pads); the FiLM
    conditioning reaches the output, and each row depends on its own conditioning vector only."""
    rng = np.random.default_rng(0)
    for horizon, channels in ((7, (8, 16)), (5, (4, 8, 16))):  # odd lengths at every level
        net = ConditionalUNet1D(3, 6, 2, channels=channels, kernel=3, cond_width=8, rngs=nnx.Rngs(0))
        x = jax.numpy.asarray(rng.normal(size=(4, horizon, 3)), np.float32)
        c = rng.normal(size=(4, 6)).astype(np.float32)
        y = np.asarray(net(x, c))
        assert y.shape == (4, horizon, 2) and np.isfinite(y).all()
        c2 = c.copy()
        c2[1] += 1.0  # move row 1's conditioning only
        y2 = np.asarray(net(x, c2))
        assert np.abs(y2[1] - y[1]).max() > 1e-3  # conditioned
        np.testing.assert_array_equal(np.delete(y2, 1, 0), np.delete(y, 1, 0))  # rows are independent


# ----------------------------------------------------------------------------- planted chunks

D, H, A, T = 4, 8, 3, 5
PLANT_CFG = {"steps": 150, "batch_size": 32, "hidden": 16, "rnd_out": 8, "unet_channels": (8, 16),
             "unet_cond_width": 16}
PLANT_LRS = (1e-3, 1e-4)


def planted_chunks(n_rollouts: int, seed: int, failure: str):
    """Rollouts of ``T`` steps, features label-free ``N(0, I)``; a success's chunk is a ramp whose slope
    per action dim is ``tanh(W e)`` (set by the step's feature). A failure's chunk is off that manifold:
    ``"jagged"`` (random ±|mean| values per horizon step) or ``"mismatched"`` (a valid ramp, of another
    feature: same chunk marginal, wrong pairing, which only a conditioned model can see)."""
    rng = np.random.default_rng(seed)
    w = np.random.default_rng(99).normal(size=(D, A))  # one manifold for train and eval
    labels = np.zeros(n_rollouts, np.int32)
    labels[rng.permutation(n_rollouts)[: n_rollouts // 2]] = 1
    feats = rng.normal(size=(n_rollouts, T, D))
    ramp = np.linspace(0.0, 1.0, H)[:, None]

    def on_manifold(e):
        return np.tanh(e @ w)[..., None, :] * ramp + 0.05 * rng.normal(size=e.shape[:-1] + (H, A))

    chunks = on_manifold(feats)
    if failure == "jagged":
        off = np.sign(rng.normal(size=chunks.shape)) * np.abs(chunks).mean() + 0.05 * rng.normal(size=chunks.shape)
    else:
        off = on_manifold(rng.normal(size=feats.shape))
    chunks = np.where(labels[:, None, None, None] == 1, off, chunks)
    return feats.reshape(-1, D).astype(np.float32), chunks.reshape(-1, H, A).astype(np.float32), labels


def _rollout_aucs(step_scores, labels):
    """AUC of each config's rollout score (max over the rollout's steps, as the headline metric)."""
    per_rollout = np.asarray(step_scores).reshape(len(step_scores), -1, T).max(-1)
    return [float(roc_auc(s, labels)) for s in per_rollout]


def _scores(method, failure, *, official=True):
    tx, ta, ty = planted_chunks(32, 0, failure)
    ex, ea, ey = planted_chunks(32, 1, failure)
    chunks = {"train_actions": ta, "eval_actions": ea} if official else {}
    s = ood.learned_ood_scores(method, tx, np.repeat(ty, T), ex, PLANT_LRS, ood.OODConfig(**PLANT_CFG), **chunks)
    return s, ey


@pytest.mark.parametrize("method", ["rnd", "logpzo"])
def test_official_backbone_scores_off_manifold_chunks_higher(method):
    """Failures' chunks are jagged, their features carry no label: the U-Net backbone separates the
    rollouts (every learning rate of the grid), the feature-only MLP cannot."""
    s, labels = _scores(method, "jagged")
    aucs = _rollout_aucs(s, labels)
    assert min(aucs) > 0.9, aucs
    mlp = _rollout_aucs(_scores(method, "jagged", official=False)[0], labels)
    assert max(mlp) < 0.8, mlp  # the signal is in the chunks only


def test_official_logpzo_sees_a_chunk_of_the_wrong_feature():
    """Failures' chunks are valid ramps of *another* feature: only a density conditioned on the
    feature can tell (the chunks' marginal is the successes'). Best of the grid: in these 150 steps
    lr 1e-4 has not yet learned the conditional (AUC ≈ 0.67 measured), lr 1e-3 has (≈ 0.96)."""
    s, labels = _scores("logpzo", "mismatched")
    aucs = _rollout_aucs(s, labels)
    assert max(aucs) > 0.9, aucs
