"""A trained organism (compact or full checkpoint) behind openpi_hooks' feature-emitting
:class:`~openpi_hooks.serving.policy.MonitoredPolicy`, as the organism's rollouts run it (built by the one
composition root, :func:`openpi_hooks.serving.factory.build`)."""

from __future__ import annotations

from pathlib import Path

from openpi_hooks.serving import factory
from openpi_hooks.small_models.organism_checkpoint import load_policy

__all__ = ["load_feature_policy", "load_policy"]


def load_feature_policy(ckpt_dir: Path, *, features: tuple[str, ...] | None = None, step: int | None = None,
                        seed: int = 0, detector: Path | None = None, num_samples: int = 0,
                        sample_temperature: float = 1.0, norm_stats: Path | None = None):
    """The organism behind openpi_hooks' monitored policy: replies carry ``safe/feature/...``
    (and a SAFE score when ``detector`` is given), exactly as the feature server's do; ``norm_stats``
    replaces the checkpoint's normalisation (:class:`openpi_hooks.serving.factory.Organism`)."""
    return factory.build(factory.PolicyOptions(
        policy=factory.Organism(dir=Path(ckpt_dir), seed=seed, step=step, norm_stats=norm_stats), features=features,
        detector=None if detector is None else Path(detector), num_samples=num_samples,
        sample_temperature=sample_temperature))
