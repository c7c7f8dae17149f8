"""Behaviour cloning of the organism's model with openpi's own ``compute_loss`` (``Pi0``'s flow
matching for π0 / π0.5, ``Pi0FAST``'s next-token cross-entropy for π0-FAST) and optax.

Checkpoint directory (the parts openpi reads are in openpi's layout)::

    OUT/
      organism.json                       model spec + training config (resuming checks it)
      assets/<suite>/norm_stats.json      openpi normalisation stats (``openpi.shared.normalize``)
      assets/tokenizer.model              the sentencepiece model the prompts were tokenised with
      assets/fast_codec.json              π0-FAST only: the FAST codec fitted on the demos
      checkpoints/<step>/params           orbax PyTree {"params": ...}: ``openpi.models.model.restore_params`` reads it
      checkpoints/<step>/train_state      optimizer state (flattened leaves) + step

The step ``s`` uses batch indices from ``default_rng([seed, s])`` and the loss RNG
``fold_in(key(seed), s)``, so a run stopped and resumed from its last checkpoint computes the
same parameters as one that never stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
from pathlib import Path
import shutil
import time

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import numpy as np
from openpi.models import model as _model
import optax
from tqdm import tqdm

from libero_runner.organism import checkpoints as _ckpt
from libero_runner.organism import dataset as _dataset
from openpi_hooks.models.jax_cache import persistent_cache_disabled
from openpi_hooks.small_models import organism_model as _model_lib
from openpi_hooks.small_models.organism_checkpoint import CONFIG_FILE, TOKENIZER_FILE
from safe_jax.shared.errors import SafeJaxError

log = logging.getLogger(__name__)



class TrainError(SafeJaxError, ValueError):
    """Training cannot start or resume (mismatched checkpoint, no data); the message says why."""


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    batch_size: int = 16
    num_steps: int = 2000
    peak_lr: float = 5e-4
    warmup_steps: int = 100
    end_lr_fraction: float = 0.1
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    augment: bool = False
    """openpi's training-time image augmentation (random crop / rotation / colour jitter)"""
    train_embedding: bool = False
    """also train PaliGemma's 257k-row token embedding (16.5 M of the ~17 M parameters, of which
    the small tokenizer uses 1024 rows); frozen, prompts keep their random (distinct) embeddings"""
    seed: int = 0


def make_optimizer(cfg: OptimConfig) -> optax.GradientTransformation:
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, cfg.peak_lr, cfg.warmup_steps, max(cfg.num_steps, cfg.warmup_steps + 1), cfg.peak_lr * cfg.end_lr_fraction
    )
    return optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm), optax.adamw(schedule, b2=0.95, weight_decay=cfg.weight_decay)
    )


def to_observation(batch: dict):
    """A training batch (uint8 images) -> openpi ``Observation`` (images in [-1, 1]); the third
    camera slot is a blank, masked out as ``LiberoInputs`` does for π0 / π0.5 and kept for
    π0-FAST (a π0-FAST batch carries ``token_ar_mask`` / ``token_loss_mask``)."""
    base = batch["base_0_rgb"]
    images = {k: batch[k].astype(jnp.float32) / 127.5 - 1.0 for k in _dataset.IMAGE_KEYS}
    images["right_wrist_0_rgb"] = jnp.zeros(base.shape, jnp.float32)
    B = base.shape[0]
    fast = "token_ar_mask" in batch
    masks = {
        "base_0_rgb": jnp.ones(B, bool), "left_wrist_0_rgb": jnp.ones(B, bool),
        "right_wrist_0_rgb": jnp.full(B, fast, bool),
    }
    return _model.Observation(
        images=images, image_masks=masks, state=batch["state"],
        tokenized_prompt=batch["tokens"], tokenized_prompt_mask=batch["token_mask"],
        token_ar_mask=batch.get("token_ar_mask"), token_loss_mask=batch.get("token_loss_mask"),
    )


# Measured here (jax 0.5.3, XLA:CPU): an executable *loaded from* JAX's persistent compilation
# cache draws constant samples from ``jax.random.beta`` (its rejection-sampling while_loop runs
# zero times), and ``Pi0.compute_loss`` draws its flow-matching times with it: every sample would
# train at t = 0.636. So training programs are compiled with that cache off, and the jitted
# functions are reused within a process (lru_cache) so that each compiles once.
# (A GraphDef is not hashable: the cache is keyed by the specs the graphdef is built from.)
@functools.lru_cache(maxsize=8)
def compiled_train_step(spec: _model_lib.ModelSpec, optim: OptimConfig):
    """(graphdef, optimizer, jitted step) for models of ``spec``."""
    graphdef = _graphdef(spec, train_embedding=optim.train_embedding)
    tx = make_optimizer(optim)
    return graphdef, tx, make_train_step(graphdef, tx, augment=optim.augment)


def _graphdef(spec: _model_lib.ModelSpec, *, train_embedding: bool):
    return _model_lib.split_model(_model_lib.abstract_model(spec), train_embedding=train_embedding)[0]


@functools.lru_cache(maxsize=8)
def compiled_eval_loss(spec: _model_lib.ModelSpec, *, train_embedding: bool = False):
    """``eval_loss(params, frozen, batch, rng)`` for the states :func:`split_model` makes."""
    fn = make_eval_loss(_graphdef(spec, train_embedding=train_embedding))

    def eval_loss(params, frozen, batch, rng):
        with persistent_cache_disabled():
            return fn(params, frozen, batch, rng)

    return eval_loss


def make_train_step(graphdef, tx, *, augment: bool):
    def loss_fn(params, frozen, batch, rng):
        model = nnx.merge(graphdef, frozen, params)
        return jnp.mean(model.compute_loss(rng, to_observation(batch), batch["actions"], train=augment))

    @jax.jit
    def step(params, opt_state, frozen, batch, rng):
        loss, grads = jax.value_and_grad(loss_fn)(params, frozen, batch, rng)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, optax.global_norm(grads)

    return step


def make_eval_loss(graphdef):
    """Mean training loss without augmentation, for a fixed ``rng`` (deterministic)."""

    @jax.jit
    def eval_loss(params, frozen, batch, rng):
        model = nnx.merge(graphdef, frozen, params)
        return jnp.mean(model.compute_loss(rng, to_observation(batch), batch["actions"], train=False))

    return eval_loss


# ----------------------------------------------------------------------------- training


@dataclasses.dataclass
class TrainResult:
    step: int
    losses: list[float]
    step_times_s: list[float]
    num_samples: int
    num_demos: int
    num_params: int
    num_trainable: int


def train(
    *,
    store: Path,
    out: Path,
    tasks: tuple[int, ...] | None,
    spec: _model_lib.ModelSpec | None = None,
    optim: OptimConfig | None = None,
    suite: str = "libero_object",
    save_every: int = 250,
    log_every: int = 25,
    progress: bool = True,
    should_stop=lambda: False,
) -> TrainResult:
    """Train (or resume training) into ``out``; returns the losses of the steps run now.

    ``spec`` / ``optim`` default to ``ModelSpec()`` / ``OptimConfig()``."""
    spec = _model_lib.ModelSpec() if spec is None else spec
    optim = OptimConfig() if optim is None else optim
    out = Path(out)
    record = {"model": dataclasses.asdict(spec), "optim": dataclasses.asdict(optim), "suite": suite,
              "tasks": None if tasks is None else sorted(tasks), "store": str(Path(store).resolve())}
    if (out / CONFIG_FILE).exists():
        old = json.loads((out / CONFIG_FILE).read_text())
        # a run recorded before a spec field existed ran with that field's default
        old["model"] = {**dataclasses.asdict(_model_lib.ModelSpec()), **old.get("model", {})}
        # a longer run may continue a shorter one (its lr schedule then follows the new length)
        same = lambda k: old.get(k) == record.get(k) or (
            k == "optim" and {**old[k], "num_steps": 0} == {**record[k], "num_steps": 0})
        diff = sorted(k for k in set(old) | set(record) if k != "store" and not same(k))
        if diff:
            raise TrainError(f"{out} holds a run with a different {', '.join(diff)}; "
                             "use a new --out (or the same settings to resume)")
    t0 = time.perf_counter()
    data = _dataset.load_training_set(store, spec, tasks=tasks, norm_stats=_maybe_norm_stats(out, suite),
                                      codec=_model_lib.load_codec(spec, out / "assets"))
    log.info("training set: %d samples from %d demos (%.1f s)", len(data), len(data.episode_keys),
             time.perf_counter() - t0)
    out.mkdir(parents=True, exist_ok=True)
    _model_lib.save_norm_stats(out / "assets" / suite, data.norm_stats)
    if not (out / "assets" / TOKENIZER_FILE).exists():  # the samples above were tokenised with it
        shutil.copyfile(_model_lib.tokenizer_model(spec), out / "assets" / TOKENIZER_FILE)
    if data.codec is not None:
        data.codec.save(out / "assets")
    (out / CONFIG_FILE).write_text(json.dumps(record, indent=1, sort_keys=True))

    model = _model_lib.make_model(spec, seed=optim.seed)
    n_params = _model_lib.param_count(model)
    graphdef, frozen, params = _model_lib.split_model(model, train_embedding=optim.train_embedding)
    n_trainable = _model_lib.param_count_state(params)
    graphdef, tx, step_fn = compiled_train_step(spec, optim)
    opt_state = tx.init(params)
    mngr = _ckpt.manager(out)
    start = 0
    if mngr.latest_step() is not None:
        params, frozen, opt_state, start = _ckpt.restore(mngr, mngr.latest_step(), params, frozen, opt_state)
        log.info("resumed from step %d", start)
    log.info("model: %d parameters, %d trained", n_params, n_trainable)
    base_key = jax.random.key(optim.seed)
    losses, times = [], []
    bar = None
    if progress:
        bar = tqdm(total=optim.num_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)
    step = start
    try:
        with persistent_cache_disabled():  # the first step compiles the train step
            while step < optim.num_steps and not should_stop():
                idx = np.random.default_rng([optim.seed, step]).integers(0, len(data), optim.batch_size)
                batch = jax.tree.map(jnp.asarray, data.batch(idx))
                ts = time.perf_counter()
                rng = jax.random.fold_in(base_key, step)
                params, opt_state, loss, gnorm = step_fn(params, opt_state, frozen, batch, rng)
                loss = float(loss)  # waits for the step
                times.append(time.perf_counter() - ts)
                losses.append(loss)
                step += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{loss:.4f}", s_per_step=f"{times[-1]:.2f}")
                if step % log_every == 0 or step == optim.num_steps:
                    recent = losses[-log_every:]
                    log.info("step %d/%d loss %.4f (mean of last %d) grad-norm %.3f %.2f s/step",
                             step, optim.num_steps, float(np.mean(recent)), len(recent), float(gnorm),
                             float(np.median(times[-log_every:])))
                if step % save_every == 0 or step == optim.num_steps:
                    _ckpt.save(mngr, step, params, frozen, opt_state)
    finally:
        if bar is not None:
            bar.close()
        if step > start and mngr.latest_step() != step:
            _ckpt.save(mngr, step, params, frozen, opt_state)  # an interrupted run keeps what it computed
        mngr.close()
    return TrainResult(step, losses, times, len(data), len(data.episode_keys), n_params, n_trainable)


def _maybe_norm_stats(out: Path, suite: str) -> dict | None:
    """A resumed run keeps the statistics it started with (the store may have grown since)."""
    path = Path(out) / "assets" / suite
    return _model_lib.load_norm_stats(path) if (path / "norm_stats.json").exists() else None

