"""The organism chain's search stages compared: successive halving against the paper's exhaustive search on
one base store, read from the stages' reports and records (``safe-jax organism pipeline``, ``search:KIND:ARM``).

    python -m benchmarks.search_halving_chain --products organisms --kind pi0 --out docs/benchmarks

Each ``search:KIND:ARM`` stage is one ``safe-jax evaluate`` of the same rollouts (the search units resume across
stretches of work), so its wall time and load are the stage record's runs, summed. Per model and search
space: each search's configuration-epochs (per split), the configuration it chose, its eval-seen and eval-unseen
ROC-AUC (mean ± std over the splits), and the rank of halving's choice in the exhaustive ranking, as
:mod:`benchmarks.search_halving` measures them in one process. The SAFE-LSTM exhaustive search of the whole
preset is projected from the measured seconds per configuration-epoch of its one-aggregation search.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import tyro

from benchmarks import common
from benchmarks.search_halving import compare, compare_line, pm, searched, training_epochs
from libero_runner.organism import pipeline

MODEL_KEYS = {"mlp": "safe_mlp", "lstm": "safe_lstm"}
# (model, exhaustive arm, halving arm) compared on the same search space
PAIRS = (("mlp", "exhaustive", "halving"), ("lstm", "lstm_one_feature_exhaustive", "lstm_one_feature_halving"))


@dataclasses.dataclass(frozen=True)
class Args:
    products: Path = Path("organisms")
    """the chain's products (``--products`` of ``safe-jax organism pipeline``)"""
    kind: str = "pi0"
    out: Path = Path("docs/benchmarks")
    name: str | None = None
    """default: search_halving_organism_KIND"""


def stage_cost(record: dict | None) -> dict | None:
    """A stage's runs, summed: wall, the mean of their load means, the highest load, how many runs."""
    runs = (record or {}).get("runs", [])
    if not record or "products" not in record:  # not finished: its runs cover part of the stage
        return None
    return {"wall_s": round(sum(r["wall_s"] for r in runs), 1), "runs": len(runs),
            "load_mean": round(sum(r["load_1m"]["mean"] for r in runs) / len(runs), 2),
            "load_max": max(r["load_1m"]["max"] for r in runs), "cpus": runs[-1].get("cpus")}


def read_arms(products: Path, kind: str) -> dict:
    """{arm: {"cost", "protocol", "n_rollouts", "features", "models": {model: searched(...)}}} for every
    finished search stage of ``kind``."""
    stages = {s.name: s for s in pipeline.stages(pipeline.default_cache(), products)}
    arms = {}
    for arm in pipeline.SEARCH_ARMS:
        stage = stages[f"search:{kind}:{arm}"]
        cost = stage_cost(pipeline.read_record(products, stage))
        report = stage.products[0] / "metrics.json"
        if cost is None or not report.is_file():
            continue
        data = json.loads(report.read_text())
        proto = data["protocol"]
        models = {}
        for model, key in MODEL_KEYS.items():
            method = next((m for m in data["methods"].values() if m["key"] == key and m.get("search")), None)
            if method is not None:
                epochs = training_epochs(proto.get("lstm_epochs"), proto["train"]["epochs"], key)
                models[model] = searched(method, epochs, len(proto["grid"]["init_seeds"]))
        arms[arm] = {"cost": cost, "protocol": {k: proto.get(k) for k in ("preset", "search", "halving_eta")},
                     "epochs": proto["train"]["epochs"], "n_rollouts": data["n_rollouts"], "models": models}
    return arms


def figures(arms: dict) -> dict:
    out = {"arms": arms, "compare": {}, "projected": {}}
    for model, ex, hv in PAIRS:
        if model in arms.get(ex, {}).get("models", {}) and model in arms.get(hv, {}).get("models", {}):
            a, b = arms[ex]["models"][model], arms[hv]["models"][model]
            k = compare({**a, "wall_s": arms[ex]["cost"]["wall_s"]}, {**b, "wall_s": arms[hv]["cost"]["wall_s"]})
            out["compare"][model] = k
    one = arms.get("lstm_one_feature_exhaustive")
    full = arms.get("halving", {}).get("models", {}).get("lstm")
    if one and "lstm" in one["models"] and full and full["rungs"]:
        per = one["cost"]["wall_s"] / (3 * one["models"]["lstm"]["config_epochs"])  # 3 splits
        n = full["rungs"][0]["configs"] * arms["halving"]["epochs"]
        out["projected"]["lstm_exhaustive_preset_wall_s"] = round(per * 3 * n, 1)
        out["projected"]["lstm_s_per_config_epoch"] = round(per, 4)
    return out


def markdown(res: dict, kind: str) -> str:
    arms = res["arms"]
    lines = [f"# The paper's search on the {kind} organism's base store: successive halving against exhaustive", ""]
    if not arms:
        return "\n".join([*lines, "No search stage of the chain has finished yet "
                                      "(`safe-jax organism pipeline --status`)."]) + "\n"
    some = next(iter(arms.values()))
    lines += [f"{some['n_rollouts']} rollouts, 3 splits, {some['epochs']} epochs; each stage one "
              "`safe-jax evaluate` (`organisms/search/KIND/ARM`), its wall the stage record's runs summed.", "",
              "| stage | models | wall | load (1-min mean / max) | runs |", "|---|---|---|---|---|"]
    for arm, a in arms.items():
        c = a["cost"]
        lines.append(f"| search:{kind}:{arm} | {', '.join(a['models'])} | {c['wall_s'] / 60:.1f} min | "
                     f"{c['load_mean']} / {c['load_max']} | {c['runs']} |")
    lines += ["", "| model | stage | config-epochs per split | chosen | eval-seen AUC | eval-unseen AUC |",
              "|---|---|---|---|---|---|"]
    for arm, a in arms.items():
        for model, m in a["models"].items():
            c = m["chosen"]
            what = f"lr {c['lr']:g}, λ {c['l2']:g}" + (f", {c['feature'].split(':')[-1]}" if "feature" in c else "")
            lines.append(f"| {model} | {arm} | {m['config_epochs']} | {what} | {pm(m['auc_seen'])} | "
                         f"{pm(m['auc_unseen'])} |")
    lines += ["\n" + compare_line(model, k) for model, k in res["compare"].items()]
    if p := res["projected"]:
        lines.append(f"\nSAFE-LSTM's exhaustive search of the whole preset, projected from its one-aggregation "
                     f"search ({p['lstm_s_per_config_epoch']:.3f} s per configuration-epoch): "
                     f"{p['lstm_exhaustive_preset_wall_s'] / 3600:.1f} h.")
    return "\n".join(lines) + "\n"


def main(a: Args) -> dict:
    res = figures(read_arms(a.products, a.kind))
    common.write(a.out, a.name or f"search_halving_organism_{a.kind}", res, markdown(res, a.kind))
    return res


if __name__ == "__main__":
    main(tyro.cli(Args))
