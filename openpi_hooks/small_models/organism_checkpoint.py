"""A trained organism's checkpoint: read in either of its two layouts, and the compact one written from the full one.

The full layout is what ``safe-jax organism train`` writes and resumes from (orbax, openpi's
layout, the optimizer state beside the parameters)::

    DIR/organism.json                 model spec + training config
    DIR/assets/<suite>/norm_stats.json, DIR/assets/tokenizer.model, DIR/assets/fast_codec.json (π0-FAST)
    DIR/checkpoints/<step>/params     every parameter, the frozen token embedding included
    DIR/checkpoints/<step>/train_state

The compact layout keeps only what training changed, so a trained organism fits in a repository::

    DIR/organism.json                 the same record, plus "compact": the step, the seed and the sha256
                                      of the frozen parameters, and the full checkpoint it came from
    DIR/assets/...                    the same files
    DIR/params.npz                    the trained parameters, keyed by their path in the model

Training never changes the frozen parameters (PaliGemma's token embedding,
:func:`~openpi_hooks.small_models.organism_model.split_model`): a compact checkpoint rebuilds them by
initialising the model from the training seed, and refuses to load when their digest differs from
the one recorded (another jax release could draw other initial values).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from pathlib import Path
import shutil

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import numpy as np

from openpi_hooks.small_models import organism_model as _model_lib
from safe_jax.shared import atomic_dir
from safe_jax.shared.errors import SafeJaxError

CONFIG_FILE = "organism.json"
TOKENIZER_FILE = "tokenizer.model"
COMPACT_PARAMS = "params.npz"
_PATH_SEP = "/"


class OrganismCheckpointError(SafeJaxError, ValueError):
    """A directory that is not a loadable organism checkpoint; the message names the file and the fix."""


@dataclasses.dataclass(frozen=True)
class Organism:
    """A loaded organism: its spec, the model's graph and complete state, and the assets its transforms need."""

    spec: _model_lib.ModelSpec
    graphdef: nnx.GraphDef
    state: nnx.State
    norm_stats: dict
    tokenizer_path: Path
    codec: object | None
    step: int
    config: dict

    def model(self):
        return nnx.merge(self.graphdef, self.state)


def read_config(ckpt_dir: Path) -> tuple[_model_lib.ModelSpec, dict]:
    path = Path(ckpt_dir) / CONFIG_FILE
    if not path.is_file():
        raise OrganismCheckpointError(f"{ckpt_dir} is not an organism checkpoint (no {CONFIG_FILE}): give the "
                                      "directory `safe-jax organism train` wrote, or a compact one (organisms/KIND)")
    try:
        cfg = json.loads(path.read_text())
        spec = _model_lib.ModelSpec(**cfg["model"])
    except (ValueError, KeyError, TypeError) as e:
        raise OrganismCheckpointError(f"{path} is not a readable organism record ({e})") from None
    return spec, cfg


def is_compact(ckpt_dir: Path) -> bool:
    return (Path(ckpt_dir) / COMPACT_PARAMS).is_file()


def full_steps(ckpt_dir: Path) -> list[int]:
    """The finished steps of a full checkpoint, oldest first (orbax's unfinished ones carry a suffix)."""
    root = Path(ckpt_dir) / "checkpoints"
    return sorted(int(p.name) for p in root.iterdir() if p.name.isdigit()) if root.is_dir() else []


def load(ckpt_dir: Path, step: int | None = None) -> Organism:
    """The organism in ``ckpt_dir``, compact or full (its latest step unless ``step``)."""
    ckpt_dir = Path(ckpt_dir)
    spec, cfg = read_config(ckpt_dir)
    if is_compact(ckpt_dir):
        got = cfg.get("compact", {}).get("step")
        if step is not None and step != got:
            raise OrganismCheckpointError(f"{ckpt_dir} is a compact checkpoint of step {got} only (asked for {step})")
        graphdef, state = _compact_state(ckpt_dir, spec, cfg)
        step = got
    else:
        graphdef, state, step = _full_state(ckpt_dir, spec, step)
    assets = ckpt_dir / "assets"
    return Organism(spec=spec, graphdef=graphdef, state=state,
                    norm_stats=_model_lib.load_norm_stats(assets / cfg["suite"]),
                    tokenizer_path=assets / TOKENIZER_FILE, codec=_model_lib.load_codec(spec, assets), step=step,
                    config=cfg)


def _full_state(ckpt_dir: Path, spec, step: int | None):
    from openpi.models import model as _openpi_model

    steps = full_steps(ckpt_dir)
    if not steps:
        raise OrganismCheckpointError(f"{ckpt_dir} has no checkpoint yet (nothing under {ckpt_dir}/checkpoints)")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise OrganismCheckpointError(f"{ckpt_dir} has no step {step} (it has {steps})")
    graphdef, state = nnx.split(_model_lib.abstract_model(spec))
    params = _openpi_model.restore_params(ckpt_dir / "checkpoints" / str(step) / "params", restore_type=np.ndarray)
    state.replace_by_pure_dict(jax.tree.map(jnp.asarray, params))
    return graphdef, state, step


def _flat(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{_PATH_SEP}{k}" if prefix else str(k)
        out.update(_flat(v, key) if isinstance(v, dict) else {key: np.asarray(v)})
    return out


def _nest(flat: dict[str, np.ndarray], like: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in like.items():
        key = f"{prefix}{_PATH_SEP}{k}" if prefix else str(k)
        out[k] = _nest(flat, v, key) if isinstance(v, dict) else jnp.asarray(flat[key])
    return out


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def _compact_state(ckpt_dir: Path, spec, cfg: dict):
    record = cfg.get("compact") or {}
    train_embedding = cfg.get("optim", {}).get("train_embedding", False)
    graphdef, frozen, trained = _model_lib.split_model(_model_lib.make_model(spec, seed=record.get("frozen_seed", 0)),
                                                       train_embedding=train_embedding)
    got = _digest(_flat(frozen.to_pure_dict()))
    if got != record.get("frozen_sha256"):
        raise OrganismCheckpointError(
            f"{ckpt_dir}: the frozen parameters rebuilt from seed {record.get('frozen_seed')} differ from the ones it "
            f"was trained with (sha256 {got[:12]} against {str(record.get('frozen_sha256'))[:12]}; written under jax "
            f"{record.get('jax')}, this is jax {jax.__version__}): load its full checkpoint instead")
    try:
        with np.load(ckpt_dir / COMPACT_PARAMS, allow_pickle=False) as z:
            flat = {k: z[k] for k in z.files}
        trained.replace_by_pure_dict(_nest(flat, trained.to_pure_dict()))
    except (OSError, ValueError, KeyError) as e:
        raise OrganismCheckpointError(f"{ckpt_dir / COMPACT_PARAMS} does not hold this model's trained parameters "
                                      f"({type(e).__name__}: {e})") from None
    return graphdef, nnx.State.merge(frozen, trained)


def write_compact(ckpt_dir: Path, out: Path, *, step: int | None = None, overwrite: bool = False) -> Path:
    """The compact checkpoint of the full one in ``ckpt_dir`` (its latest step unless ``step``), published
    as ``out`` at once; ``out`` then loads (:func:`load`) to the same parameters, bit for bit."""
    ckpt_dir = Path(ckpt_dir)
    if is_compact(ckpt_dir):
        raise OrganismCheckpointError(f"{ckpt_dir} is compact already; give the full checkpoint it was made from")
    organism = load(ckpt_dir, step)
    train_embedding = organism.config.get("optim", {}).get("train_embedding", False)
    _, frozen, trained = _model_lib.split_model(organism.model(), train_embedding=train_embedding)
    frozen_seed = organism.config.get("optim", {}).get("seed", 0)
    _, rebuilt, _ = _model_lib.split_model(_model_lib.make_model(organism.spec, seed=frozen_seed),
                                           train_embedding=train_embedding)
    frozen_flat = _flat(frozen.to_pure_dict())
    if _digest(frozen_flat) != _digest(_flat(rebuilt.to_pure_dict())):
        raise OrganismCheckpointError(f"{ckpt_dir}: its frozen parameters are not the ones seed {frozen_seed} "
                                      "initialises, so a compact checkpoint could not rebuild them")
    record = {**organism.config, "compact": {
        "step": organism.step, "frozen_seed": frozen_seed, "frozen_sha256": _digest(frozen_flat),
        "trained_sha256": _digest(_flat(trained.to_pure_dict())), "jax": jax.__version__,
        "source": str(ckpt_dir.resolve())}}
    buf = io.BytesIO()
    np.savez_compressed(buf, **_flat(trained.to_pure_dict()))
    with atomic_dir.publishing(out, overwrite=overwrite) as tmp:
        (tmp / CONFIG_FILE).write_text(json.dumps(record, indent=1, sort_keys=True))
        (tmp / COMPACT_PARAMS).write_bytes(buf.getvalue())
        shutil.copytree(ckpt_dir / "assets", tmp / "assets")
    return Path(out)


def load_policy(ckpt_dir: Path, *, step: int | None = None, seed: int = 0, num_flow_steps: int = 10,
                default_prompt: str | None = None, norm_stats: Path | None = None):
    """openpi ``Policy`` over the organism in ``ckpt_dir`` (compact or full), with the transforms it was
    trained with; ``num_flow_steps`` applies to π0 / π0.5 (π0-FAST decodes its model's default tokens).
    ``norm_stats``: a directory holding openpi's ``norm_stats.json`` to normalise with instead of the
    checkpoint's own (a wrong one reproduces a deployment with a broken normalisation)."""
    from openpi_hooks.models import openpi_policy

    o = load(ckpt_dir, step)
    spec = o.spec
    stats = o.norm_stats if norm_stats is None else _override_norm_stats(Path(norm_stats), o.norm_stats)
    metadata = {"organism": str(Path(ckpt_dir).resolve()), "organism_step": o.step, "organism_kind": spec.kind}
    if norm_stats is not None:
        metadata["organism_norm_stats"] = str(Path(norm_stats).resolve())
    return openpi_policy.make(
        o.model(),
        transforms=[*_default_prompt(default_prompt),
                    *_model_lib.input_transforms(spec, stats, o.tokenizer_path, codec=o.codec)],
        output_transforms=_model_lib.output_transforms(spec, stats, o.tokenizer_path, codec=o.codec),
        sample_kwargs={"num_steps": num_flow_steps} if not spec.fast else {},
        metadata=metadata,
        seed=seed,
    )


def _override_norm_stats(directory: Path, own: dict) -> dict:
    """The norm stats in ``directory``, refused in one line unless they cover the checkpoint's keys and shapes."""
    if not (directory / "norm_stats.json").is_file():
        raise OrganismCheckpointError(f"--norm-stats {directory}: no norm_stats.json there (openpi's format)")
    try:
        stats = _model_lib.load_norm_stats(directory)
    except (ValueError, KeyError, TypeError) as e:
        raise OrganismCheckpointError(
            f"--norm-stats {directory}/norm_stats.json is not openpi's format ({e})") from None
    for key, st in own.items():
        if key not in stats or np.shape(stats[key].mean) != np.shape(st.mean):
            raise OrganismCheckpointError(f"--norm-stats {directory}: its '{key}' statistics do not match the "
                                          f"checkpoint's (shape {np.shape(st.mean)})")
    return stats


def _default_prompt(prompt: str | None) -> list:
    if prompt is None:
        return []
    from openpi import transforms as _transforms

    return [_transforms.InjectDefaultPrompt(prompt)]
