"""The failure detectors published since the paper, as registry entries: FIPER (RND-OE, ACE and their AND
rule as the authors' code computes them, and the earlier KDE reading of ACE), TDQC (on SAFE's features and
on token probabilities), VLA-FAIL's ACC and LLMD (per token, per call), and ActProbe (actions only).

They are rows of their own group, shown below Table 1's; :mod:`safe_jax.baselines.registry` joins them
into the one registry (``BASELINES``, ``--methods``). Each scorer's formula and where it departs from
its authors' code: docs/newer_detectors.md.
"""

from __future__ import annotations

from safe_jax.baselines import actprobe, fiper, llmd, tdqc
from safe_jax.baselines import chunk_consistency as acc
from safe_jax.baselines.baseline_spec import (
    Baseline,
    needs_all,
    needs_features,
    needs_overlap,
    needs_samples,
    needs_tokens,
)
from safe_jax.baselines.store_keys import STORE_ACTIONS

NEWER = "Newer"

NEWER_BASELINES: tuple[Baseline, ...] = (
    # the windowed indicators are thresholded as they are (FIPER sums nothing over the rollout): no cumsum
    Baseline(key="fiper_rnd", name="FIPER RND-OE", group=NEWER, grid=fiper.grid_of("rnd"), cumsum=False,
             uses_features=True, needs_samples=False, why_not=needs_features, score_grid=fiper.score_grid_for("rnd")),
    Baseline(key="fiper_ace", name="FIPER ACE", group=NEWER, grid=fiper.grid_of("ace"), cumsum=False,
             uses_features=False, needs_samples=True, why_not=needs_samples, score_grid=fiper.score_grid_for("ace")),
    Baseline(key="fiper", name="FIPER (RND ∧ ACE)", group=NEWER, grid=fiper.grid_of("and"), cumsum=False,
             uses_features=True, needs_samples=True, why_not=needs_all(needs_features, needs_samples),
             score_grid=fiper.score_grid_for("and")),
    # the earlier reading of the paper's text (KDE over raw actions, window mean), kept to compare with
    Baseline(key="fiper_ace_kde", name="FIPER ACE (KDE reading)", group=NEWER, grid=fiper.grid_of("ace", "kde"),
             cumsum=False, uses_features=False, needs_samples=True, why_not=needs_samples,
             score_grid=fiper.score_grid_for("ace", "kde")),
    # a per-call probability: a cumsum would no longer be one, so it is not searched
    Baseline(key="tdqc", name="TDQC (SAFE features)", group=NEWER, grid={"lam": tdqc.LAMBDAS}, cumsum=False,
             uses_features=True, needs_samples=False, why_not=needs_features,
             score_grid=tdqc.score_grid_for("features"), scores_are_probabilities=True),
    Baseline(key="tdqc_tokens", name="TDQC (token probs)", group=NEWER, grid={"lam": tdqc.LAMBDAS}, cumsum=False,
             uses_features=False, needs_samples=False, why_not=needs_tokens,
             score_grid=tdqc.score_grid_for("token_probs"), scores_are_probabilities=True),
    Baseline(key="acc", name="ACC", group=NEWER, grid={"standardise": acc.STANDARDISE}, cumsum=True,
             uses_features=False, needs_samples=False, why_not=needs_overlap(STORE_ACTIONS),
             score_grid=acc.score_grid),
    Baseline(key="llmd", name="LLMD (per token)", group=NEWER, grid={"classes": llmd.CLASSES}, cumsum=True,
             uses_features=True, needs_samples=False, why_not=llmd.why_no_tokens,
             score_grid=llmd.score_grid_for(per_token=True)),
    Baseline(key="llmd_call", name="LLMD (per call)", group=NEWER, grid={"classes": llmd.CLASSES}, cumsum=True,
             uses_features=True, needs_samples=False, why_not=needs_features,
             score_grid=llmd.score_grid_for(per_token=False)),
    # actions only: a per-call probability from a task-conditioned LSTM, not summed over time
    Baseline(key="actprobe", name="ActProbe", group=NEWER, grid={"conditioning": actprobe.CONDITIONING},
             cumsum=False, uses_features=False, needs_samples=False, why_not=needs_overlap(STORE_ACTIONS),
             score_grid=actprobe.score_grid_for(), scores_are_probabilities=True),
)
