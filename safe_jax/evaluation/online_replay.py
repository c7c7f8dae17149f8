"""Offline replay of a rollout store as a deployment stream: static and online calibration side by
side (what ``safe-jax online`` runs), with the stream metrics (their table and running-FPR plot:
:mod:`safe_jax.reports.online_report`).

A stream is a detector's eval-unseen episodes (by default) in collection order (``finished_at``)
or in seeded shuffles. Every method starts from the band calibrated on the checkpoint's eval-seen
successes; "static" keeps it, the online variants adapt it (:mod:`safe_jax.method.online`). Metrics per
stream: FPR on successes, TPR on failures, T-det (first flag / length over failures, 1 if never,
as :func:`safe_jax.evaluation.metrics.cp_metrics` defines it), and the running FPR after each success.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses

import jax.numpy as jnp
from jaxtyping import Float, Int
import numpy as np

from safe_jax.method import online
from safe_jax.shared.array_types import Orders

PerStream = Float[np.ndarray, "a o"]
Running = Float[np.ndarray, "a o n"]
Firsts = Int[np.ndarray, "a o n"]
PerOrder = Int[np.ndarray, "o n"]

STATIC = "static"


def method_configs(gamma_aci: float, gamma_quantile: float, slots: int) -> dict[str, online.OnlineConfig]:
    """static plus the four online variants compared (rule × global/per-task)."""
    return {
        STATIC: online.OnlineConfig(rule="aci", gamma=0.0, slots=1),
        "aci": online.OnlineConfig(rule="aci", gamma=gamma_aci, slots=1),
        "aci-task": online.OnlineConfig(rule="aci", gamma=gamma_aci, per_task=True, slots=slots),
        "quantile": online.OnlineConfig(rule="quantile", gamma=gamma_quantile, slots=1),
        "quantile-task": online.OnlineConfig(rule="quantile", gamma=gamma_quantile, per_task=True, slots=slots),
    }


def stream_orders(finished_at: Sequence[str | None], n_shuffles: int, seed: int = 0) -> Orders:
    """Row 0: collection order (``finished_at``, ties and missing times by position); then
    ``n_shuffles`` seeded permutations."""
    n = len(finished_at)
    times = [(t or "", i) for i, t in enumerate(finished_at)]
    rows = [np.array([i for _, i in sorted(times)], np.int64)]
    rng = np.random.default_rng(seed)
    rows += [rng.permutation(n) for _ in range(n_shuffles)]
    return np.stack(rows)


@dataclasses.dataclass(frozen=True)
class StreamResult:
    """One method on one split's streams: [α, order] summaries and [α, order, episode] curves."""

    fpr: PerStream
    tpr: PerStream
    t_det: PerStream
    running_fpr: Running  # after each episode: flagged successes / successes so far (NaN before the first)
    w: Running  # the multiplier each episode was monitored with
    first: Firsts  # first flagged step (-1: never)
    success: PerOrder  # 1 where the stream's episode succeeded


def stream_metrics(first: Firsts, w: Running, labels: PerOrder,
                   lengths: PerOrder) -> StreamResult:
    first, labels, lengths = np.asarray(first), np.asarray(labels)[None], np.asarray(lengths)[None]
    flagged = first >= 0
    succ, fail = labels == 0, labels == 1
    n_succ = np.cumsum(succ, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        running = np.where(n_succ > 0, np.cumsum(flagged & succ, -1) / n_succ, np.nan)
        fpr = (flagged & succ).sum(-1) / succ.sum(-1)
        tpr = (flagged & fail).sum(-1) / fail.sum(-1)
        rel = np.where(flagged, (first + 1) / np.maximum(lengths, 1), 1.0)
        t_det = np.where(fail, rel, 0.0).sum(-1) / fail.sum(-1)
    return StreamResult(fpr=fpr, tpr=tpr, t_det=t_det, running_fpr=running, w=np.asarray(w), first=first,
                        success=succ[0].astype(np.int32))


def replay_scores(
    calib_scores: np.ndarray, calib_lengths: np.ndarray, scores: np.ndarray, mask: np.ndarray, lengths: np.ndarray,
    labels: np.ndarray, tasks: np.ndarray, alphas: Sequence[float], orders: Orders,
    methods: Mapping[str, online.OnlineConfig], *, length: int, cp_seed: int = 0,
    reference_bands: np.ndarray | None = None, band_only: bool = False,
) -> dict[str, StreamResult]:
    """Every method on every (α, order) stream of the given episodes, from bands calibrated on
    ``calib_scores`` (successes). ``reference_bands`` [α, T] (a checkpoint's): checked to equal the
    recomputed bands, so the replay starts from exactly the band the detector ships with. ``band_only``:
    start from ``reference_bands`` alone (μ = 0, h = band; what a server with only a checkpoint has),
    so only the quantile rule runs and its γ is in units of the whole band."""
    parts = [online.parts_from_calibration(calib_scores, calib_lengths, a, seed=cp_seed, length=length)
             for a in alphas]
    if reference_bands is not None:
        for a, p, ref in zip(alphas, parts, reference_bands, strict=True):
            mine = np.asarray(online.band_for(p, online.initial_w(p)))
            tol = 1e-5 * (1.0 + float(np.max(np.abs(ref))))
            if mine.shape != ref.shape or float(np.max(np.abs(mine - ref))) > tol:
                raise online.OnlineStateError(
                    f"the checkpoint's band at α={a:g} is not the one its eval-seen successes give "
                    "(recalibrated on other data, e.g. with --all-successes?)")
    if band_only:
        if reference_bands is None:
            raise online.OnlineStateError("band_only replay needs the reference bands")
        parts = [online.parts_from_band(b, a) for a, b in zip(alphas, reference_bands, strict=True)]
        methods = {m: c for m, c in methods.items() if m == STATIC or c.rule == "quantile"}
        methods[STATIC] = online.OnlineConfig(rule="quantile", gamma=0.0)
    stacked = online.stack_parts(parts)
    _, uniq = np.unique(np.asarray(tasks), return_inverse=True)  # task ids -> slots 0..k-1
    labels_o, lengths_o = np.asarray(labels)[orders], np.asarray(lengths)[orders]
    out = {}
    for name, cfg in methods.items():
        r = online.replay_orders(cfg, stacked, scores, mask, labels, jnp.asarray(uniq), orders)
        out[name] = stream_metrics(np.asarray(r.first), np.asarray(r.w), labels_o, lengths_o)
    return out


def combine(per_split: Sequence[Mapping[str, StreamResult]]) -> dict[str, dict[str, np.ndarray]]:
    """Per method, each metric as [α, split·order] (streams of every split side by side)."""
    names = per_split[0].keys()
    return {m: {k: np.concatenate([getattr(r[m], k) for r in per_split], axis=1) for k in ("fpr", "tpr", "t_det")}
            for m in names}


def coverage_gap(combined: Mapping[str, Mapping[str, np.ndarray]], alphas: Sequence[float]) -> dict[str, float]:
    """Per method: mean over α and streams of |FPR − α| (how far the false-alarm promise is missed)."""
    a = np.asarray(alphas)[:, None]
    return {m: float(np.nanmean(np.abs(d["fpr"] - a))) for m, d in combined.items()}


def to_json(combined: Mapping[str, Mapping[str, np.ndarray]], alphas: Sequence[float]) -> dict:
    return {"alphas": [float(a) for a in alphas],
            "methods": {m: {k: np.asarray(v).tolist() for k, v in d.items()} for m, d in combined.items()},
            "coverage_gap": coverage_gap(combined, alphas)}
