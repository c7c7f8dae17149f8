"""Does successive halving choose as well as the paper's exhaustive search, and how much sooner? Both searches of
one store's preset space, under the paper's protocol, one after the other in one process.

    python -m benchmarks.search_halving --store STORE --preset pi0-libero --models mlp --out docs/benchmarks

Per model: each search's wall time and the load average beside it, its configuration-epochs, the configuration
it chose with its eval-seen and eval-unseen ROC-AUC (mean ± std over the splits), the rank of halving's choice
in the exhaustive ranking (by eval-seen AUC averaged over the splits, the selection statistic), and whether
halving's choice's eval-seen AUC lies inside the exhaustive best's seed interval (mean ± std over the splits).
``--arms halving`` runs halving alone (the exhaustive LSTM search is hours on a CPU), with the exhaustive wall
projected from halving's measured seconds per configuration-epoch.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import time

import numpy as np
import tyro

from benchmarks import common
from safe_jax.evaluation import evaluate, presets
from safe_jax.evaluation.protocol_config import ProtocolConfig
from safe_jax.method import training
from safe_jax.rollouts.store import available_features, load_rollouts


@dataclasses.dataclass(frozen=True)
class Args:
    store: Path
    preset: str | None = "pi0-libero"
    """the search space (None: every feature of the store × the default lr × λ grid)"""
    models: tuple[str, ...] = ("mlp",)
    arms: tuple[str, ...] = ("exhaustive", "halving")
    epochs: int = 1000
    eta: int = 3
    out: Path = Path("runs/bench")
    name: str = "search_halving"


def _arm(batches, pcfg: ProtocolConfig) -> dict:
    load0 = common.load_average()
    t0 = time.perf_counter()
    row = next(iter(evaluate.run_protocol(batches, pcfg, progress=True).methods.values()))
    wall = time.perf_counter() - t0
    epochs = training_epochs(pcfg.lstm_epochs, pcfg.train.epochs, row.key)
    return {"wall_s": round(wall, 1), "load_start": load0, "load_end": common.load_average(),
            **searched(row.to_json(), epochs, len(pcfg.grid.init_seeds))}


def searched(method: dict, epochs: int, init_seeds: int) -> dict:
    """What one SAFE row's search chose and cost, from its metrics.json entry (``MethodResult.to_json``)."""
    per_seed = method["per_seed"]
    seen = [s["auc_seen"] for s in per_seed]
    unseen = [s["auc_unseen"] for s in per_seed]
    chosen = per_seed[0]["config"]
    points = [p["config"] for p in per_seed[0]["grid_auc_seen"]]
    info = method["search"].get("halving")
    n = len(points) // max(1, init_seeds)
    return {"config_epochs": info["config_epochs"] if info else n * epochs,
            "chosen": chosen, "chosen_index": points.index(chosen), "mean_auc_seen": method["search"]["mean_auc_seen"],
            "auc_seen": [float(np.mean(seen)), float(np.std(seen))],
            "auc_unseen": [float(np.mean(unseen)), float(np.std(unseen))],
            "auc_seen_per_split": seen, "rungs": info["rungs"] if info else None}


def training_epochs(lstm_epochs: int | None, epochs: int, key: str) -> int:
    return lstm_epochs if key == "safe_lstm" and lstm_epochs else epochs


def compare(ex: dict, hv: dict) -> dict:
    means = np.asarray(ex["mean_auc_seen"], float)
    order = np.argsort(-np.where(np.isnan(means), -np.inf, means), kind="stable")
    rank = int(np.where(order == hv["chosen_index"])[0][0]) + 1
    lo, hi = ex["auc_seen"][0] - ex["auc_seen"][1], ex["auc_seen"][0] + ex["auc_seen"][1]
    return {"rank_of_halving_choice": rank, "of": int(np.isfinite(means).sum()),
            "halving_seen_in_exhaustive_best_interval": bool(lo <= hv["auc_seen"][0] <= hi),
            "speedup_wall": round(ex["wall_s"] / hv["wall_s"], 2)}


def markdown(res: dict) -> str:
    lines = [f"# Successive halving against the exhaustive search: {res['preset']} on {res['store']}", "",
             f"{res['splits']} splits, {res['epochs']} epochs, η = {res['eta']}; features in the "
             f"store: {len(res['features'])} of the preset's {res['preset_features']}.", "",
             "| model | search | wall | load (1-min, start → end) | config-epochs | chosen | eval-seen AUC | "
             "eval-unseen AUC |", "|---|---|---|---|---|---|---|---|"]
    for model, arms in res["models"].items():
        for name in ("exhaustive", "halving"):
            a = arms.get(name)
            if a is None:
                continue
            c = a["chosen"]
            proj = " (projected)" if a.get("projected") else ""
            lines.append(f"| {model} | {name} | {a['wall_s'] / 60:.1f} min{proj} | "
                         f"{a.get('load_start', ['–'])[0]} → {a.get('load_end', ['–'])[0]} | {a['config_epochs']} | "
                         + (f"lr {c['lr']:g}, λ {c['l2']:g}" + (f", {c['feature'].split(':')[-1]}" if 'feature' in c
                                                                 else "") if c else "–")
                         + f" | {pm(a.get('auc_seen'))} | {pm(a.get('auc_unseen'))} |")
        if "compare" in arms:
            lines.append("\n" + compare_line(model, arms["compare"]) + "\n")
    return "\n".join(lines) + "\n"


def compare_line(model: str, k: dict) -> str:
    """:func:`compare`'s verdict as a sentence."""
    return (f"{model}: halving's choice ranks {k['rank_of_halving_choice']} of {k['of']} in the exhaustive ranking; "
            f"its eval-seen AUC is {'inside' if k['halving_seen_in_exhaustive_best_interval'] else 'outside'} the "
            f"exhaustive best's seed interval (mean ± std); wall {k['speedup_wall']}x shorter.")


def pm(v) -> str:
    return "–" if not v else f"{v[0]:.4f} ± {v[1]:.4f}"


def main(a: Args) -> dict:
    have = available_features(a.store)
    space = have if a.preset is None else presets.get(a.preset).features()
    wanted = [f for f in space if f in have]
    batches = {f: load_rollouts(a.store, f) for f in wanted}
    res = {"store": str(a.store), "preset": a.preset, "features": wanted,
           "preset_features": len(space), "epochs": a.epochs, "eta": a.eta,
           "splits": 3, "models": {}}
    for model in a.models:
        arms = {}
        for name in a.arms:
            pcfg = ProtocolConfig(models=(model,), preset=a.preset, train=training.TrainConfig(epochs=a.epochs),
                                  search=name, halving_eta=a.eta)
            arms[name] = _arm(batches, pcfg)
        if "exhaustive" not in arms and "halving" in arms:  # projected from halving's own cost per config-epoch
            hv = arms["halving"]
            n = hv["rungs"][0]["configs"]
            per = hv["wall_s"] / hv["config_epochs"]
            arms["exhaustive"] = {"projected": True, "wall_s": round(per * n * a.epochs, 1),
                                  "config_epochs": n * a.epochs, "chosen": None}
        elif "exhaustive" in arms and "halving" in arms:
            arms["compare"] = compare(arms["exhaustive"], arms["halving"])
        res["models"][model] = arms
    common.write(a.out, f"{a.name}", res, markdown(res))
    return res


if __name__ == "__main__":
    main(tyro.cli(Args))
