"""The drift alarm's two files: the **reference** a deployment is compared with, and a deployment's **state**.

* The reference (``safe-jax audit`` writes it as ``reference.json``; ``safe-jax serve --drift-reference`` reads
  it): the calibration deployment's per-episode statistics, which detector (feature, α, band, content hash) and
  statistic they were computed with, and that detector's calibrated flag counts on them (the TPR and FPR the
  label-free success rate inverts).
* The state (``safe-jax serve --drift-state``): every finished deployment episode's statistic, flag and p-value
  and the alarm's path, in the order the episodes finished. Loading replays the p-values through
  :func:`~safe_jax.method.drift.stream_update`, so a restarted server continues the very path it was on, and a
  file whose recorded path disagrees with its own p-values is refused.

Both are JSON, written atomically (old or new, never half); a file that does not fit is one
:class:`DriftFileError` line.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from safe_jax.method import drift
from safe_jax.shared import atomic
from safe_jax.shared.errors import SafeJaxError

REFERENCE_FORMAT = "safe-jax drift reference"
STATE_FORMAT = "safe-jax drift state"
REFERENCE_NAME = "reference.json"  # what `safe-jax audit` writes into its --out


class DriftFileError(SafeJaxError, ValueError):
    """A drift reference or state file that is missing, unreadable or does not fit; the message says which."""


@dataclasses.dataclass(frozen=True)
class DetectorIdentity:
    """What a reference's statistics depend on: the detector's feature, α and calibrated band, and its
    checkpoint's content hash ('' for a detector that was never saved)."""

    feature: str
    alpha: float
    band: tuple[float, ...]
    content_sha256: str = ""

    @classmethod
    def of(cls, monitor) -> DetectorIdentity:
        """A :class:`~safe_jax.method.monitor.Monitor`'s identity: its checkpoint's band at its α."""
        return cls(feature=monitor.feature_name, alpha=float(monitor.alpha),
                   band=tuple(float(b) for b in np.asarray(monitor.params["band"], np.float32)),
                   content_sha256=monitor.content_sha256)

    def mismatch(self, other: DetectorIdentity) -> str | None:
        """Why ``other`` is not this detector, or None."""
        if self.content_sha256 and other.content_sha256 and self.content_sha256 != other.content_sha256:
            return f"checkpoint content {self.content_sha256[:12]}… vs {other.content_sha256[:12]}…"
        if self.feature != other.feature:
            return f"feature {self.feature!r} vs {other.feature!r}"
        if not math.isclose(self.alpha, other.alpha, rel_tol=1e-6):
            return f"α = {self.alpha:g} vs {other.alpha:g}"
        if len(self.band) != len(other.band) or not np.allclose(self.band, other.band, rtol=1e-6, atol=0):
            return f"a band of {len(self.band)} steps vs {len(other.band)} (or other thresholds)"
        return None


@dataclasses.dataclass(frozen=True)
class CalibrationCounts:
    """The detector's flags on the reference episodes: ``tp`` of ``failures`` and ``fp`` of ``successes``."""

    tp: int
    failures: int
    fp: int
    successes: int


@dataclasses.dataclass(frozen=True)
class DriftReference:
    statistic: drift.Statistic
    values: tuple[float, ...]
    """one statistic per reference episode"""
    counts: CalibrationCounts
    detector: DetectorIdentity
    source: str = ""
    """where the reference episodes came from (a store path), for the reader"""

    def to_json(self) -> dict:
        return {"format": REFERENCE_FORMAT, "statistic": self.statistic, "values": list(self.values),
                "counts": dataclasses.asdict(self.counts), "detector": dataclasses.asdict(self.detector),
                "source": self.source}

    @property
    def sha256(self) -> str:
        """A digest of the content (not of the file's bytes): a state names the reference it was built on."""
        return hashlib.sha256(json.dumps(self.to_json(), sort_keys=True).encode()).hexdigest()


def save_reference(path: str | os.PathLike, ref: DriftReference) -> Path:
    return atomic.write_text(path, json.dumps(ref.to_json(), indent=1) + "\n")


def _read_json(path: Path, what: str, fmt: str) -> dict:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise DriftFileError(f"{path}: no {what} there") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DriftFileError(f"{path}: not a readable {what} ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise DriftFileError(f"{path}: format {got!r}, expected {fmt!r}")
    return obj


def load_reference(path: str | os.PathLike) -> DriftReference:
    path = Path(path)
    obj = _read_json(path, "drift reference", REFERENCE_FORMAT)
    try:
        ref = DriftReference(statistic=obj["statistic"], values=tuple(float(v) for v in obj["values"]),
                             counts=CalibrationCounts(**obj["counts"]),
                             detector=DetectorIdentity(**{**obj["detector"],
                                                          "band": tuple(float(b) for b in obj["detector"]["band"])}),
                             source=str(obj.get("source", "")))
    except (KeyError, TypeError, ValueError) as e:
        raise DriftFileError(f"{path}: a drift reference with a missing or malformed entry ({type(e).__name__}: "
                             f"{e})") from None
    if ref.statistic not in drift.STATISTICS:
        raise DriftFileError(f"{path}: statistic {ref.statistic!r}, expected one of {', '.join(drift.STATISTICS)}")
    if not ref.values or not all(math.isfinite(v) for v in ref.values):
        raise DriftFileError(f"{path}: the reference needs at least one statistic, all finite")
    c = ref.counts
    if not (0 <= c.tp <= c.failures and 0 <= c.fp <= c.successes and c.failures + c.successes == len(ref.values)):
        raise DriftFileError(f"{path}: calibration counts {dataclasses.asdict(c)} do not fit "
                             f"{len(ref.values)} reference episodes")
    return ref


@dataclasses.dataclass(frozen=True)
class Episode:
    """One finished deployment episode as the alarm saw it."""

    statistic: float
    flagged: bool
    p: float
    log_martingale: float
    log_sr: float


@dataclasses.dataclass(frozen=True)
class DriftState:
    reference_sha256: str
    delta: float
    seed: int
    episodes: tuple[Episode, ...] = ()

    def to_json(self) -> dict:
        return {"format": STATE_FORMAT, "reference_sha256": self.reference_sha256, "delta": self.delta,
                "seed": self.seed, "episodes": [dataclasses.asdict(e) for e in self.episodes]}


def save_state(path: str | os.PathLike, state: DriftState) -> Path:
    """Atomically, with the directory synced: a crash at any point leaves the previous state or this one."""
    return atomic.write_text(path, json.dumps(state.to_json()) + "\n", sync_dir=True)


def replay(pvalues: Sequence[float]) -> tuple[drift.Stream, list[tuple[float, float]]]:
    """The stream state after ``pvalues`` and, per episode, (log M_n, log R_n)."""
    s, path = drift.stream_init(), []
    for p in pvalues:
        s = drift.stream_update(s, p)
        path.append((float(drift.stream_log_martingale(s)), float(s.log_sr)))
    return s, path


def load_state(path: str | os.PathLike) -> tuple[DriftState, drift.Stream]:
    """The saved state and its stream, replayed from the p-values (refused if the recorded path differs)."""
    path = Path(path)
    obj = _read_json(path, "drift state", STATE_FORMAT)
    try:
        state = DriftState(reference_sha256=str(obj["reference_sha256"]), delta=float(obj["delta"]),
                           seed=int(obj["seed"]), episodes=tuple(Episode(**e) for e in obj["episodes"]))
    except (KeyError, TypeError, ValueError) as e:
        raise DriftFileError(f"{path}: a drift state with a missing or malformed entry ({type(e).__name__}: "
                             f"{e})") from None
    stream, replayed = replay([e.p for e in state.episodes])
    for i, (e, (log_m, log_sr)) in enumerate(zip(state.episodes, replayed, strict=True)):
        if not (math.isclose(e.log_martingale, log_m, rel_tol=1e-5, abs_tol=1e-5)
                and math.isclose(e.log_sr, log_sr, rel_tol=1e-5, abs_tol=1e-5)):
            raise DriftFileError(f"{path}: episode {i}'s recorded alarm path does not follow from its p-values "
                                 "(edited or damaged)")
    return state, stream
