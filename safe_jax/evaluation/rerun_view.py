"""Stored rollouts as a Rerun recording: per episode, the failure score against the CP band on a
timeline of policy calls, the first flag as a text event, the outcome, and the camera frames when
``collect --video`` recorded them.

Rerun is an optional extra (``pip install 'safe-jax[rerun]'``): this module imports it only inside
the functions that log, and no other module of the core imports this one, so the core stays
importable without it. The scores themselves (:func:`traces`) need only numpy and the core.

Layout: one recording per file, one entity subtree per episode, ``/episode/<key>/...``, all on the
same ``call`` (policy call index) and ``env_step`` timelines, so the viewer can overlay episodes
and scrub them together::

    /episode/<key>/info             TextDocument (static): instruction, outcome, failure mode, source
    /episode/<key>/safe/score       Scalars over ``call``
    /episode/<key>/safe/threshold   Scalars over ``call`` (the band, extended by its last value)
    /episode/<key>/safe/flag        TextLog at the first call with score >= threshold (none if never)
    /episode/<key>/camera           Image per call (the frame the policy saw), when a video exists
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import errno
import json
import os
from pathlib import Path
import shutil
from typing import Any

import numpy as np

from safe_jax.evaluation import evaluate
from safe_jax.method import checkpoint, conformal
from safe_jax.rollouts.store import StoreError, episode_path, read_episode, read_manifest
from safe_jax.rollouts.video import episode_frames
from safe_jax.shared import atomic
from safe_jax.shared.errors import OutputError

APPLICATION_ID = "safe-jax"
TIMELINE = "call"
FLAG_LEVEL = "WARN"


@dataclasses.dataclass(frozen=True)
class EpisodeTrace:
    """What the view shows of one stored episode (``T`` = its policy calls)."""

    key: str
    score: np.ndarray  # float32 [T]
    threshold: np.ndarray  # float32 [T]
    env_step: np.ndarray  # int64 [T]
    meta: dict
    source: str  # where the score came from: "detector <path>" or "stored monitor/*"

    @property
    def first_flag(self) -> int | None:
        """The first call that flags under the monitor's rule (score and threshold finite), or None."""
        finite = np.isfinite(self.score) & np.isfinite(self.threshold)
        hit = finite & np.asarray(conformal.flags(self.score, self.threshold, conformal.MONITOR_FLAG_RULE))
        return int(np.argmax(hit)) if hit.any() else None

    @property
    def outcome(self) -> str:
        if self.meta.get("error"):
            return "error"
        return "success" if self.meta["success"] else "failure"


def entity(key: str, *parts: str) -> str:
    """The entity path of episode ``key`` (a store key: letters, digits, '_', '-', '.')."""
    return "/".join(("", "episode", key, *parts))


# ----------------------------------------------------------------------------- scores (no rerun)


def _select(store: Path, episodes: Sequence[str] | None) -> list[dict]:
    recs = read_manifest(store)
    if not episodes:  # as the detectors see a store: an episode that ended in an error is no outcome
        return [r for r in recs if not r.get("error")]
    by_key = {r["key"]: r for r in recs}
    if unknown := [k for k in episodes if k not in by_key]:
        raise StoreError(f"store {store} has no episode {unknown[0]!r} ({len(by_key)} episodes, e.g. "
                         f"{next(iter(by_key), '-')})")
    return [by_key[k] for k in dict.fromkeys(episodes)]


def traces(store: str | os.PathLike, *, detector: str | os.PathLike | None = None,
           episodes: Sequence[str] | None = None, alpha: float | None = None) -> list[EpisodeTrace]:
    """Per selected episode, the score and threshold the view logs: computed by ``detector`` (its
    offline scores and calibrated band at ``alpha``, default the checkpoint's) if given, else read
    from the episode's stored ``monitor/score`` and ``monitor/threshold`` (what the server replied)."""
    store = Path(store)
    recs = _select(store, episodes)
    if detector is not None:
        return _detector_traces(store, Path(detector), recs, alpha)
    out = []
    for r in recs:
        _, arrays = read_episode(episode_path(store, r["key"]), num_steps=r.get("num_steps"))
        if "monitor/score" not in arrays or "monitor/threshold" not in arrays:
            raise StoreError(f"episode {r['key']} of {store} has no stored monitor/score and monitor/threshold "
                             "(it was collected without a detector): pass --detector")
        out.append(EpisodeTrace(r["key"], np.asarray(arrays["monitor/score"], np.float32),
                                np.asarray(arrays["monitor/threshold"], np.float32),
                                np.asarray(arrays["env_step"], np.int64), r, "stored monitor/*"))
    return out


def _detector_traces(store: Path, detector: Path, recs: list[dict], alpha: float | None) -> list[EpisodeTrace]:
    det, batch = checkpoint.load_with_rollouts(detector, store, include_errors=False)
    row_of = {k: i for i, k in enumerate(batch.keys)}
    if missing := [r["key"] for r in recs if r["key"] not in row_of]:
        raise StoreError(f"episode {missing[0]} of {store} ended in an error and has no scores to show")
    rows = np.array([row_of[r["key"]] for r in recs], dtype=np.int64)
    scores = evaluate.detector_scores(det.config, det.params, batch, rows)
    band = np.asarray(conformal.extend_band(det.band(alpha), scores.shape[-1]), np.float32)
    out = []
    for i, (r, row) in enumerate(zip(recs, rows, strict=True)):
        n = int(batch.lengths[row])
        out.append(EpisodeTrace(r["key"], np.asarray(scores[i, :n], np.float32), band[:n].copy(),
                                np.asarray(batch.env_steps[row, :n], np.int64), r, f"detector {detector}"))
    return out


# ----------------------------------------------------------------------------- logging (rerun)


def _info_markdown(tr: EpisodeTrace) -> str:
    m = tr.meta
    first = tr.first_flag
    lines = [f"# {tr.key}: {tr.outcome}", f"**instruction**: {m.get('instruction', '')}",
             f"**outcome**: {tr.outcome}"]
    if m.get("failure_mode"):
        lines.append(f"**failure mode**: {m['failure_mode']}")
    if m.get("error"):
        lines.append(f"**error**: {m['error']}")
    lines += [f"**score**: {tr.source}", f"**first flag**: {'never' if first is None else f'call {first}'}",
              f"**task**: {m.get('task_id')} {m.get('task_name', '')}", f"**policy calls**: {len(tr.score)}"]
    return "\n\n".join(lines)


def log_episode(rec: Any, tr: EpisodeTrace, frames: np.ndarray | None = None, *, jpeg_quality: int | None = 85) -> None:
    """Log one episode into the recording stream ``rec`` (a ``rerun.RecordingStream``)."""
    import rerun as rr

    T = len(tr.score)
    rec.log(entity(tr.key, "info"), rr.TextDocument(_info_markdown(tr), media_type="text/markdown"), static=True)
    rec.log(entity(tr.key, "safe", "score"), rr.SeriesLines(names="score", colors=[230, 90, 40], widths=2),
            static=True)
    rec.log(entity(tr.key, "safe", "threshold"), rr.SeriesLines(names="threshold", colors=[60, 120, 220], widths=2),
            static=True)
    indexes = [rr.TimeColumn(TIMELINE, sequence=np.arange(T)), rr.TimeColumn("env_step", sequence=tr.env_step)]
    for name, values in (("score", tr.score), ("threshold", tr.threshold)):
        rec.send_columns(entity(tr.key, "safe", name), indexes=indexes,
                         columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
    if (first := tr.first_flag) is not None:
        rec.set_time(TIMELINE, sequence=first)
        rec.set_time("env_step", sequence=int(tr.env_step[first]))
        rec.log(entity(tr.key, "safe", "flag"), rr.TextLog(
            f"failure predicted at call {first}: score {tr.score[first]:.4g} >= threshold {tr.threshold[first]:.4g}",
            level=FLAG_LEVEL))
    if frames is not None:
        if len(frames) < T:
            raise StoreError(f"episode {tr.key}: its video has {len(frames)} frames for {T} policy calls")
        for t in range(T):  # frame t is the observation of call t (the video's last frame is the final state)
            rec.set_time(TIMELINE, sequence=t)
            rec.set_time("env_step", sequence=int(tr.env_step[t]))
            img = rr.Image(frames[t])
            rec.log(entity(tr.key, "camera"), img.compress(jpeg_quality) if jpeg_quality else img)
    rec.reset_time()


def blueprint(key: str, *, camera: bool = True):
    """A default layout for episode ``key``: camera (if it has frames) and info beside the score plot
    and the flag log, on the ``call`` timeline."""
    import rerun.blueprint as rrb

    left = [rrb.TextDocumentView(origin=entity(key, "info"), name="episode")]
    if camera:
        left.insert(0, rrb.Spatial2DView(origin=entity(key, "camera"), name="camera"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left),
            rrb.Vertical(rrb.TimeSeriesView(origin=entity(key, "safe"), name="failure score vs CP band"),
                         rrb.TextLogView(origin=entity(key), name="events"), row_shares=[3, 1]),
            column_shares=[2, 3]),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=True,
    )


def write_view(store: str | os.PathLike, save: str | os.PathLike, *, detector: str | os.PathLike | None = None,
               episodes: Sequence[str] | None = None, alpha: float | None = None, jpeg_quality: int | None = 85,
               overwrite: bool = False) -> list[EpisodeTrace]:
    """Write the view of ``store``'s episodes to the ``.rrd`` file ``save`` (atomically: a temp file in
    the same directory, renamed when complete). An existing file is kept unless ``overwrite``."""
    import rerun as rr

    save = Path(save)
    if save.exists() and not overwrite:
        raise StoreError(f"{save} exists; pass --overwrite to replace it")
    trs = traces(store, detector=detector, episodes=episodes, alpha=alpha)
    frames = {tr.key: episode_frames(store, tr.meta) for tr in trs}  # read (and checked) before writing anything
    with atomic.replacing(save) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"view:{Path(store).resolve()}")
        rr.set_log_time_enabled(False, recording=rec)  # a view of stored data: its content, not when it was made
        layout = blueprint(trs[0].key, camera=frames[trs[0].key] is not None) if trs else None
        try:
            rec.save(str(tmp), default_blueprint=layout)
            rec.send_recording_name(f"safe-jax view {Path(store).name}")
            rec.log("/", rr.TextDocument(json.dumps({"store": str(store), "episodes": len(trs),
                                                     "source": trs[0].source if trs else None})), static=True)
            for tr in trs:
                log_episode(rec, tr, frames[tr.key], jpeg_quality=jpeg_quality)
            rec.flush()
            rec.disconnect()
        except RuntimeError as e:  # Rerun's file writer failed (a full disk); its error carries no errno
            free = shutil.disk_usage(save.parent).free
            raise OutputError(save, OSError(errno.ENOSPC if free < (1 << 20) else errno.EIO,
                                            f"the Rerun file writer failed ({e}); {free} bytes free on "
                                            f"{save.parent}: free space and rerun")) from None
    return trs


def read_columns(path: str | os.PathLike, timeline: str = TIMELINE) -> dict[str, dict[str, list]]:
    """What a saved ``.rrd`` holds, read back with Rerun's own reader: ``{entity: {column: values}}``,
    each temporal entity's rows sorted by ``timeline`` (its values under the column ``timeline``); what
    was logged static is under ``entity + ":static"``. Component values are Rerun's lists (e.g.
    ``Scalars:scalars`` -> [[s]])."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path + (":static" if chunk.is_static else ""), {})
        for name in batch.schema.names:
            if name != "rerun.controls.RowId" and name != "log_time":
                cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    for cols in out.values():
        if timeline in cols:
            order = np.argsort(np.asarray(cols[timeline]), kind="stable")
            for name in cols:
                if len(cols[name]) != len(order):
                    raise ValueError(f"{path}: an entity mixes rows with and without the {timeline!r} timeline")
                cols[name] = [cols[name][i] for i in order]
    return out
