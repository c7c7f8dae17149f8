"""The flag rule has one definition, :func:`safe_jax.method.conformal.flags`, and ``--flag-rule`` reaches every
row: no other module compares a score with a band or threshold, and ``at_or_above`` changes a baseline's row
where its scores tie the band."""

from __future__ import annotations

import io
from pathlib import Path
import tokenize

import numpy as np

from safe_jax.baselines import harness
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.method import conformal
from tests import planted

REPO = Path(__file__).resolve().parents[1]
COMPARISONS = {">", ">=", "<", "<="}
BAND_WORDS = ("band", "threshold", "thresh")


_OPEN, _CLOSE = "([{", ")]}"
_STOP_WORDS = {"and", "or", "not", "if", "else", "in", "is", "for", "lambda", "return"}


def _operand_names(tokens, i, step):
    """The names the operand next to the comparison at ``tokens[i]`` is made of (``step`` -1: left, +1: right),
    outside any brackets: ``band[t]`` is ``band``, ``first_flag(s, band)`` is ``first_flag``."""
    into, out_of = (_OPEN, _CLOSE) if step > 0 else (_CLOSE, _OPEN)
    names, depth, j = [], 0, i + step
    while 0 <= j < len(tokens):
        t = tokens[j]
        if t.type in (tokenize.NEWLINE, tokenize.NL):
            break
        if t.type == tokenize.OP:
            if t.string in into:
                depth += 1
            elif t.string in out_of:
                if depth == 0:
                    break
                depth -= 1
            elif depth == 0 and t.string != ".":
                break
        elif t.type == tokenize.NAME:
            if depth == 0 and t.string in _STOP_WORDS:
                break
            if depth == 0:
                names.append(t.string)
        j += step
    return names


def band_comparisons(path: Path) -> list[int]:
    """The lines of every comparison in ``path``'s code (strings and comments aside) of a named quantity with a
    band or threshold (``band > 0``, a range check, is not a flag)."""
    toks = [t for t in tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
            if t.type not in (tokenize.COMMENT, tokenize.STRING)]
    hits = []
    for i, t in enumerate(toks):
        if t.type == tokenize.OP and t.string in COMPARISONS:
            left, right = _operand_names(toks, i, -1), _operand_names(toks, i, +1)
            if left and right and any(w in name.lower() for name in left + right for w in BAND_WORDS):
                hits.append(t.start[0])
    return hits


def test_only_conformal_flags_compares_a_score_with_its_band(tmp_path):
    files = [p for pkg in ("safe_jax", "openpi_hooks", "libero_runner") for p in (REPO / pkg).rglob("*.py")]
    hits = {str(p.relative_to(REPO)): lines for p in files if (lines := band_comparisons(p))}
    assert len(hits.pop("safe_jax/method/conformal.py", [])) == 2  # flags(): its two rules
    assert hits == {}
    # the scanner sees a comparison when there is one, and not in a string or a comment
    probe = tmp_path / "probe.py"
    probe.write_text("x = 1\nhit = score >= band[t]\nok = 'score > band'  # score > threshold\nn = a > b\n"
                     "f = flag(s, band) >= 0 and band > 0\ng = s[i] > self.threshold\n")
    assert band_comparisons(probe) == [2, 6]


def test_flags_is_the_rule_it_names():
    s, b = np.array([0.5, 1.0, 1.5]), np.array([1.0, 1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(conformal.flags(s, b, "above")), [False, False, True])
    np.testing.assert_array_equal(np.asarray(conformal.flags(s, b, "at_or_above")), [False, True, True])
    assert conformal.PAPER_FLAG_RULE == "above" and conformal.MONITOR_FLAG_RULE == "at_or_above"


def test_at_or_above_changes_a_baseline_row_where_scores_tie_the_band():
    # successes execute a constant chunk, so STAC-Single scores them 0 at every call and their band is 0:
    # under s_t > δ_t they never flag, under s_t ≥ δ_t every one of them does at its first call
    b = planted.planted_batch(plant=("chunks",), n_tasks=8, per_task=10, signal=0.5)
    b.extras["actions"][b.labels == 0] = 0.0
    tnr = {}
    for rule in conformal.FLAG_RULES:
        run = harness.run_baselines(b, seeds=(0,), methods=("stac_single",), measure=MeasureOptions(flag_rule=rule),
                                    log=None)
        assert run.measure.flag_rule == rule
        tnr[rule] = run.methods["stac_single"].summary.cp_unseen.tnr.mean
    assert tnr == {"above": 1.0, "at_or_above": 0.0}
