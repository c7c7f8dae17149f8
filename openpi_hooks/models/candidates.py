"""K candidate action chunks, each with its own raw last-layer features, in one traceable call: what
``--on-flag resample`` scores and chooses from.

Candidate 0 is the plain draw: the call's own key (π0/π0.5: the flow noise ``Policy.infer`` would start
from, or the ``noise`` given; π0-FAST: its token stream), so it is the chunk ``--on-flag report`` sends,
up to the rounding of a batched sampler. Candidates 1..K-1 use ``split(fold_in(key, CANDIDATE_STREAM), K-1)``,
a stream apart from the one ``--num-samples`` draws from (``fold_in(key, 1)``).

Which kinds can draw K different chunks: π0 and π0.5 always (different flow noise); π0-FAST only when
it decodes at a temperature > 0 — a greedy decode gives K copies of one chunk (:func:`cannot_sample`). How each
kind draws them is its adapter's (:meth:`openpi_hooks.models.kinds.ModelKind.candidates`).

The sampler is vmapped over the candidates. π0's prefix (images + prompt through the VLM) does not
depend on the noise, so it stays unbatched and runs once; only the flow loop runs K-wide. π0-FAST's
prefill is shared the same way, but its early-stopping decode loop, vmapped, selects every candidate's
carry at every step (see :func:`openpi_hooks.models.pi0_fast_features.sample_tokens_k`).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from openpi_hooks.models import kinds

CANDIDATE_STREAM = 2  # fold_in constant of the extra candidates' keys


def candidate_keys(rng, k: int):
    """[rng, *split(fold_in(rng, CANDIDATE_STREAM), k - 1)]: candidate 0 keeps the call's key."""
    extra = jax.random.split(jax.random.fold_in(rng, CANDIDATE_STREAM), k - 1)
    return jnp.concatenate([rng[None], extra])


def cannot_sample(kind: str | kinds.ModelKind, model, sample_kwargs: dict[str, Any]) -> str:
    """Why this policy cannot draw K different chunks ('' when it can): its kind's answer."""
    return kinds.get(kind).cannot_sample(model, sample_kwargs)


def sample_candidates(kind: str | kinds.ModelKind, model, rng, observation, k: int, sample_kwargs: dict[str, Any],
                      *, noise=None, **options) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(actions [K, B, ...], raw features {key: [K, B, ...]}) of K candidates (see the module doc), drawn by the
    kind's :meth:`~openpi_hooks.models.kinds.ModelKind.candidates`. ``noise`` (π0/π0.5): candidate 0's flow
    noise [B, H, a] instead of its key's. Traceable."""
    if not isinstance(k, int) or k < 2:
        raise ValueError(f"k must be a Python int >= 2 (static), got {k!r}")
    kw = {key: v for key, v in sample_kwargs.items() if key != "noise"}
    return kinds.get(kind).candidates(model, candidate_keys(rng, k), observation, kw, noise=noise, **options)
