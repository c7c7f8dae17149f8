"""The drift alarm's evidence tables from the organism chain's audits (``drift:KIND``): false alarms on the
in-distribution stream, detection delays elsewhere, the naive windowed binomial test beside it, and the
label-free success estimate against the true rate.

    python -m benchmarks.drift_evidence --products organisms --kind pi0 --out docs/benchmarks

Per audited stream (``PRODUCTS/drift/KIND/*/audit.json``): the share of the audit's random orderings whose
martingale ever reaches 1/δ, with its Wilson 95 % interval (on the in-distribution stream, the fresh episodes of
the detector's seen tasks, that share is the false-alarm rate and must be at most δ within it), the median and
IQR of the first alarm, the same share for the windowed binomial test over the same orderings, and the success
estimate beside the true rate. The windowed test's false-alarm share is also shown against the stream's
length, on streams of flags drawn independently at the in-distribution stream's own flag rate (its null
exactly): the martingale's share is bounded by δ at any length (Ville), the windowed test's grows.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import tyro

from benchmarks import common
from safe_jax.evaluation import drift_audit
from safe_jax.method import drift_files

IN_DISTRIBUTION = "libero_object_fresh_seen"  # the chain's fresh episodes of the detector's seen tasks
WINDOW, LEVEL = 20, 0.05
LENGTHS = (20, 50, 100, 200, 500, 1000)


@dataclasses.dataclass(frozen=True)
class Args:
    products: Path = Path("organisms")
    kind: str = "pi0"
    out: Path = Path("docs/benchmarks")
    name: str | None = None
    """default: drift_organism_KIND"""
    streams: int = 1000
    """streams per length for the windowed test's growth with length"""
    seed: int = 0
    """of those streams (the audited streams' orderings are the audits' own)"""


def stream_row(audit: dict, reference: drift_files.DriftReference) -> dict:
    """One audited stream: the martingale's alarm shares and delays (from the audit), the windowed binomial
    test over the same orderings, and the success estimate against the truth."""
    st, orders = audit["stream"], audit["orderings"]
    n, k = st["episodes"], orders["n"]
    c = reference.counts
    p0 = (c.tp + c.fp) / (c.failures + c.successes)  # the reference's flag rate: the binomial test's null
    perm = np.asarray(drift_audit.seeded_orderings(n, k, orders["seed"]))
    first = drift_audit.windowed_binomial_alarms(np.asarray(st["flagged"], bool)[perm], p0, window=WINDOW,
                                                 level=LEVEL)
    shares = [{"delta": d, "share": s, "ci95": common.wilson_interval(round(s * k), k), "delay": list(q)}
              for d, s, q in zip(orders["deltas"], orders["share_alarmed"], orders["delay_median_q25_q75"],
                                 strict=True)]
    hit = first[first >= 0] + 1
    return {"episodes": n, "reference_episodes": audit["reference"]["episodes"], "orderings": k,
            "flag_rate": float(np.mean(st["flagged"])) if n else None, "reference_flag_rate": p0,
            "martingale": shares,
            "windowed": {"share": float((first >= 0).mean()),
                         "ci95": common.wilson_interval(int((first >= 0).sum()), k),
                         "delay": [float(x) for x in np.percentile(hit, [50, 25, 75])] if hit.size else None},
            "success_rate": audit["success_rate"]}


def windowed_growth(flag_rate: float, streams: int, seed: int) -> list[dict]:
    """The windowed test's false-alarm share against the stream's length, on independent flags at its null."""
    rng = np.random.default_rng(seed)
    out = []
    for length in LENGTHS:
        if length < WINDOW:
            continue
        flags = rng.random((streams, length)) < flag_rate
        first = drift_audit.windowed_binomial_alarms(flags, flag_rate, window=WINDOW, level=LEVEL)
        alarmed = int((first >= 0).sum())
        out.append({"length": length, "share": alarmed / streams, "ci95": common.wilson_interval(alarmed, streams)})
    return out


def read_audits(products: Path, kind: str) -> dict:
    rows = {}
    for audit_path in sorted((products / "drift" / kind).glob("*/audit.json")):
        audit = json.loads(audit_path.read_text())
        if "statistic" not in audit["stream"]:
            continue  # written before the audit kept its per-episode values and its orderings' seed
        reference = drift_files.load_reference(audit_path.parent / drift_files.REFERENCE_NAME)
        rows[audit_path.parent.name] = stream_row(audit, reference)
    return rows


def _ci(x: dict) -> str:
    return f"{x['share']:.3f} [{x['ci95'][0]:.3f}, {x['ci95'][1]:.3f}]"


def _delay(q) -> str:
    return "–" if not q or q[0] is None or np.isnan(q[0]) else f"{q[0]:.0f} [{q[1]:.0f}, {q[2]:.0f}]"


def markdown(res: dict) -> str:
    rows = res["streams"]
    lines = [f"# The drift alarm on the {res['kind']} organism's stores", ""]
    if not rows:
        return "\n".join([*lines, "No audit of the chain's `drift:KIND` stage has been written yet."]) + "\n"
    deltas = [m["delta"] for m in next(iter(rows.values()))["martingale"]]
    head = "| stream | episodes | " + " | ".join(f"martingale alarmed, δ = {d:g} | delay" for d in deltas) + \
        f" | windowed binomial ({WINDOW}, {LEVEL:g}) alarmed | delay | success estimate [95 %] | true |"
    lines += [f"Share of {next(iter(rows.values()))['orderings']} random orderings that ever alarm, with its "
              "Wilson 95 % interval; delay: median [IQR] episodes to the first alarm among those that alarm. "
              f"`{IN_DISTRIBUTION}` is the in-distribution stream: its alarms are false alarms.", "",
              head, "|" + "---|" * (head.count("|") - 1)]
    for name, r in rows.items():
        sr = r["success_rate"]
        est = ("undefined" if sr.get("undefined") else f"{sr['estimate']:.3f} [{sr['low']:.3f}, {sr['high']:.3f}]")
        cells = [f"{_ci(m)} | {_delay(m['delay'])}" for m in r["martingale"]]
        true = "–" if sr.get("true") is None else f"{sr['true']:.3f}"
        lines.append(f"| {name} | {r['episodes']} | " + " | ".join(cells) +
                     f" | {_ci(r['windowed'])} | {_delay(r['windowed']['delay'])} | {est} | {true} |")
    if res["growth"]:
        lines += ["", f"The windowed binomial test's false-alarm share against the stream's length (flags drawn "
                      f"independently at the in-distribution flag rate {res['growth_flag_rate']:.3f}, "
                      f"{res['streams_per_length']} streams per length):", "",
                  "| episodes | windowed test alarmed |", "|---|---|"]
        lines += [f"| {g['length']} | {_ci(g)} |" for g in res["growth"]]
    return "\n".join(lines) + "\n"


def main(a: Args) -> dict:
    rows = read_audits(a.products, a.kind)
    rate = rows.get(IN_DISTRIBUTION, {}).get("flag_rate")
    res = {"kind": a.kind, "streams": rows, "window": WINDOW, "level": LEVEL, "streams_per_length": a.streams,
           "growth_flag_rate": rate, "growth": windowed_growth(rate, a.streams, a.seed) if rate else []}
    common.write(a.out, a.name or f"drift_organism_{a.kind}", res, markdown(res))
    return res


if __name__ == "__main__":
    main(tyro.cli(Args))
