"""Expert demos -> training samples of the organism's model (π0, π0.5 or π0-FAST): one sample per
recorded observation, labelled with the next ``action_horizon`` clean expert actions (past the
episode's end the last action repeats, as openpi's LeRobot loader clamps its action window to the
episode). For π0-FAST the action chunk is also in the tokens, through a FAST codec fitted on these
demos' chunks."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from pathlib import Path

from jaxtyping import Float, Int
import numpy as np
from openpi import transforms as _transforms

from libero_runner.organism.demos import DEMO_KIND
from openpi_hooks.small_models import organism_model as _model_lib
from openpi_hooks.small_models.fast_codec import FASTCodec
from safe_jax.rollouts.store import EPISODE_DIR, StoreError, read_episode, read_manifest
from safe_jax.shared.errors import SafeJaxError

IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb")  # the third π0 camera slot is a masked blank


class DatasetError(SafeJaxError, ValueError):
    """The demo store cannot make a training set (no successful demos of the tasks, bad arrays)."""


@dataclasses.dataclass(frozen=True)
class TrainingSet:
    images: dict[str, np.ndarray]  # key -> [N, 224, 224, 3] uint8
    state: np.ndarray  # [N, action_dim] float32, normalised and padded
    tokens: np.ndarray  # [N, L] int32
    token_mask: np.ndarray  # [N, L] bool
    actions: np.ndarray  # [N, H, action_dim] float32, normalised and padded
    task_ids: np.ndarray  # [N] int32
    episode_keys: tuple[str, ...]
    norm_stats: dict
    token_ar_mask: np.ndarray | None = None  # [N, L] int32, π0-FAST only (0 prefix, 1 postfix)
    token_loss_mask: np.ndarray | None = None  # [N, L] bool, π0-FAST only (the postfix tokens)
    codec: FASTCodec | None = None  # π0-FAST only

    def __len__(self) -> int:
        return int(self.state.shape[0])

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        out = {k: v[idx] for k, v in self.images.items()}
        out.update(state=self.state[idx], tokens=self.tokens[idx], token_mask=self.token_mask[idx],
                   actions=self.actions[idx])
        if self.token_ar_mask is not None:
            out.update(token_ar_mask=self.token_ar_mask[idx], token_loss_mask=self.token_loss_mask[idx])
        return out


def action_chunks(
    step_actions: Float[np.ndarray, "n a"], starts: Int[np.ndarray, " c"], horizon: int
) -> Float[np.ndarray, "c h a"]:
    """[n, a] per-step actions -> [len(starts), horizon, a], indices clamped to the last step."""
    idx = np.minimum(np.asarray(starts)[:, None] + np.arange(horizon)[None], len(step_actions) - 1)
    return step_actions[idx]


def demo_samples(meta: dict, arrays: dict, horizon: int) -> dict[str, np.ndarray]:
    """(images, state, action chunk) for every recorded step of one demo (raw, not normalised)."""
    for k in ("image", "wrist_image", "state", "expert_actions", "env_step"):
        if k not in arrays:
            raise DatasetError(f"demo {meta.get('key')} has no '{k}' array (recorded without cameras?)")
    n = int(meta["num_policy_steps"])
    R = arrays["expert_actions"].shape[1]
    steps = arrays["expert_actions"].reshape(-1, arrays["expert_actions"].shape[-1])[:n]
    starts = np.arange(len(arrays["env_step"])) * R
    return {
        "image": arrays["image"],
        "wrist_image": arrays["wrist_image"],
        "state": arrays["state"].astype(np.float32),
        "actions": action_chunks(steps, starts, horizon).astype(np.float32),
    }


def successful_demos(store, tasks: Sequence[int] | None) -> list[dict]:
    recs = [r for r in read_manifest(store) if r.get("kind") == DEMO_KIND and r["success"] and r.get("error") is None]
    if tasks is not None:
        recs = [r for r in recs if r["task_id"] in set(tasks)]
    if not recs:
        raise DatasetError(f"{store} holds no successful expert demos of tasks {list(tasks) if tasks else 'any'}")
    return recs


def load_training_set(
    store, spec: _model_lib.ModelSpec, *, tasks: Sequence[int] | None = None, norm_stats: dict | None = None,
    codec: FASTCodec | None = None,
) -> TrainingSet:
    """Every successful demo of ``tasks`` through openpi's LIBERO input pipeline.

    ``norm_stats`` default: computed from these demos (state and action chunks); ``codec`` (π0-FAST
    only) default: fitted on these demos' normalised action chunks."""
    recs = successful_demos(store, tasks)
    raw = []
    for rec in recs:
        try:
            meta, arrays = read_episode(Path(store) / EPISODE_DIR / f"{rec['key']}.npz")
        except StoreError as e:
            raise DatasetError(str(e)) from e
        raw.append((meta, demo_samples(meta, arrays, spec.action_horizon)))
    if norm_stats is None:
        norm_stats = _model_lib.compute_norm_stats(
            np.concatenate([s["state"] for _, s in raw]), np.concatenate([s["actions"] for _, s in raw])
        )
    fast = spec.fast
    if fast and codec is None:
        codec = _model_lib.fit_codec(spec, norm_stats, np.concatenate([s["actions"] for _, s in raw]))
    pipeline = _transforms.compose(_model_lib.input_transforms(spec, norm_stats, codec=codec))
    cols: dict[str, list] = {k: [] for k in (*IMAGE_KEYS, "state", "tokens", "token_mask", "actions", "task_ids",
                                             "token_ar_mask", "token_loss_mask")}
    keys = []
    for meta, s in raw:
        for i in range(len(s["state"])):
            out = pipeline({
                "observation/image": s["image"][i],
                "observation/wrist_image": s["wrist_image"][i],
                "observation/state": s["state"][i],
                "actions": s["actions"][i],
                "prompt": meta["instruction"],
            })
            for k in IMAGE_KEYS:
                cols[k].append(out["image"][k])
            cols["state"].append(out["state"])
            cols["tokens"].append(out["tokenized_prompt"])
            cols["token_mask"].append(out["tokenized_prompt_mask"])
            cols["actions"].append(out["actions"])
            cols["task_ids"].append(meta["task_id"])
            if fast:
                cols["token_ar_mask"].append(out["token_ar_mask"])
                cols["token_loss_mask"].append(out["token_loss_mask"])
        keys.append(meta["key"])
    return TrainingSet(
        images={k: np.stack(cols[k]).astype(np.uint8) for k in IMAGE_KEYS},
        state=np.stack(cols["state"]).astype(np.float32),
        tokens=np.stack(cols["tokens"]).astype(np.int32),
        token_mask=np.stack(cols["token_mask"]).astype(bool),
        actions=np.stack(cols["actions"]).astype(np.float32),
        task_ids=np.asarray(cols["task_ids"], np.int32),
        episode_keys=tuple(keys),
        norm_stats=norm_stats,
        token_ar_mask=np.stack(cols["token_ar_mask"]).astype(np.int32) if fast else None,
        token_loss_mask=np.stack(cols["token_loss_mask"]).astype(bool) if fast else None,
        codec=codec if fast else None,
    )
