"""The one composition root of a monitored policy: which openpi policy (a checkpoint, openpi's default for an
environment, a tiny model, an organism) and the monitor around it, built from one options value
(:class:`PolicyOptions`, validated once, when it is made).

``safe-jax serve`` (whose options extend :class:`PolicyOptions`), the collector's in-process policies
(``collect --policy tiny:KIND``, ``organism:DIR``, ``--policy.config/--policy.dir``) and the organism's rollouts
all build theirs with :func:`build`. Bad options are one-line :class:`~safe_jax.shared.errors.ConfigError` s
before openpi loads: this module imports openpi only where a policy is built.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
from pathlib import Path
from typing import Literal

import tyro

from openpi_hooks.models import kinds
from openpi_hooks.serving.drift_watch import DriftWatch
from openpi_hooks.serving.on_flag import OnFlagConfig, check_options
from openpi_hooks.serving.online_band import OnlineBand
from safe_jax.method.monitor import load_monitor
from safe_jax.shared import checks
from safe_jax.shared.acting_options import DEFAULT_RULE, OnFlag, ResampleRule
from safe_jax.shared.errors import ConfigError

logger = logging.getLogger(__name__)


class EnvMode(enum.Enum):
    ALOHA = "aloha"
    ALOHA_SIM = "aloha_sim"
    DROID = "droid"
    LIBERO = "libero"


@dataclasses.dataclass
class Checkpoint:
    """Load a policy from a trained checkpoint."""

    config: str
    """openpi training config name (e.g. pi0_libero)"""
    dir: str
    """checkpoint directory (e.g. checkpoints/pi0_libero/exp/10000, or a gs:// path)"""


@dataclasses.dataclass
class Default:
    """openpi's default checkpoint for ``--env``."""


@dataclasses.dataclass
class Tiny:
    """A random-weight tiny model of the real openpi classes with LIBERO transforms (tests, demos)."""

    model: kinds.StockName = "pi0"
    seed: int = 0


@dataclasses.dataclass
class Organism:
    """A model organism trained on this project's LIBERO demos: a compact checkpoint (e.g. organisms/pi0) or the
    full one `safe-jax organism train` wrote."""

    dir: Path
    seed: int = 0
    """seed of the policy's sampling noise"""
    step: tyro.conf.Suppress[int | None] = None
    """a full checkpoint's step (None: its latest); not on the command line"""
    norm_stats: Path | None = None
    """a directory holding openpi's norm_stats.json to normalise with instead of the checkpoint's own (a wrong
    one reproduces a deployment whose normalisation is broken)"""


PolicySource = Checkpoint | Default | Tiny | Organism

ORGANISM_EXAMPLE_PROMPT = "pick up the alphabet soup and place it in the basket"  # a task the organisms were taught

# upstream serve_policy.py's defaults per environment (config name, checkpoint), as of 2026-06
DEFAULT_CHECKPOINT = {
    EnvMode.ALOHA: ("pi05_aloha", "gs://openpi-assets/checkpoints/pi05_base"),
    EnvMode.ALOHA_SIM: ("pi0_aloha_sim", "gs://openpi-assets/checkpoints/pi0_aloha_sim"),
    EnvMode.DROID: ("pi05_droid", "gs://openpi-assets/checkpoints/pi05_droid"),
    EnvMode.LIBERO: ("pi05_libero", "gs://openpi-assets/checkpoints/pi05_libero"),
}


@dataclasses.dataclass
class PolicyOptions:
    """Which policy, and the monitor around it: ``serve``'s options without the server's."""

    env: EnvMode = EnvMode.ALOHA_SIM
    """environment whose default checkpoint `policy:default` serves (and whose example the self-check uses)"""
    default_prompt: str | None = None
    """prompt used when an observation carries none"""
    episode_idle_s: float = 5.0
    """a gap longer than this between a reply and the next request starts a new monitor episode (0: never);
    5 s sits between the gaps of openpi's LIBERO example within an episode and at an env reset
    (openpi_hooks.serving.episodes)"""
    detector: Path | None = None
    """SAFE detector checkpoint (from `safe-jax train`); omit for collection mode (features only)"""
    alpha: float | None = None
    """CP significance level (unset: the checkpoint's)"""
    online_state: Path | None = None
    """online calibration: clients report outcomes (safe/outcome) and the band adapts; its state file, loaded
    if it exists (else started at the checkpoint's band) and saved atomically after every outcome"""
    online_gamma: float | None = None
    """step of the band multiplier per outcome (quantile tracking); default 0.2 for a new state, else the file's"""
    drift_reference: Path | None = None
    """deployment-drift alarm: the reference `safe-jax audit --detector` of this detector wrote (reference.json);
    each finished episode updates an alarm whose false-alarm probability is at most --drift-delta, at GET /status"""
    drift_state: Path | None = None
    """the drift alarm's state file: loaded if it exists (a restart continues it), saved after every episode"""
    drift_delta: float = 0.01
    """the drift alarm's false-alarm probability: it alarms when its martingale reaches 1/δ"""
    on_monitor_error: Literal["flag", "ignore"] = "flag"
    """what `safe/flag` says when the detector cannot run (NaN feature, mismatched detector)"""
    features: tuple[str, ...] | None = None
    """aggregated features to emit, e.g. 'pi0/pre_velocity:hori=mean,diff=last' (unset: per model)"""
    num_samples: int = 0
    """extra action samples per call for the sample-consistency baselines (safe/samples/actions)"""
    sample_temperature: float = 1.0
    """π0-FAST decoding temperature of the extra samples"""
    entropy_vocab: Literal["full", "action"] = "full"
    """π0-FAST token entropy over the full vocabulary or only the FAST action tokens"""
    on_flag: OnFlag = "report"
    """what a flag does: 'report' it (safe/flag only), 'resample' (send the best of --candidates K chunks drawn
    in the same call) or 'halt' (safe/halt and a hold action from the episode's first flag on); see docs/acting.md"""
    candidates: int = 0
    """K candidate chunks per call of --on-flag resample (>= 2)"""
    resample_rule: ResampleRule = DEFAULT_RULE
    """--on-flag resample's choice: 'only_if_flagged' (the plain chunk unless it would flag, then the lowest
    score), 'lowest_score', 'lowest_increment' (the same choice as lowest_score: one start state)"""
    policy: PolicySource = dataclasses.field(default_factory=Default)

    def __post_init__(self):
        if self.alpha is not None:
            checks.alpha(self.alpha)  # calibrated in the detector: load_monitor checks, before the policy loads
        checks.at_least(self.num_samples, 0, name="--num-samples")
        check_options(self.on_flag, self.candidates, self.resample_rule, has_detector=self.detector is not None)
        if not self.sample_temperature >= 0:
            raise ConfigError(f"--sample-temperature must be >= 0, got {self.sample_temperature}")
        if not self.episode_idle_s >= 0:
            raise ConfigError(f"--episode-idle-s must be >= 0 (0: no idle rule), got {self.episode_idle_s}")
        if self.online_state is not None and self.detector is None:
            raise ConfigError("--online-state needs --detector (it adapts the detector's band)")
        if self.online_gamma is not None and not self.online_gamma > 0:
            raise ConfigError(f"--online-gamma must be > 0, got {self.online_gamma}")
        if self.online_gamma is not None and self.online_state is None:
            raise ConfigError("--online-gamma needs --online-state")
        checks.alpha(self.drift_delta, name="--drift-delta")
        if self.drift_reference is not None and self.detector is None:
            raise ConfigError("--drift-reference needs --detector (its scores are what the alarm watches)")
        if (self.drift_reference is None) != (self.drift_state is None):
            raise ConfigError("give --drift-reference and --drift-state together: the state file keeps the alarm "
                              "across restarts")
        if isinstance(self.policy, Tiny) and self.policy.model not in kinds.STOCK_NAMES:
            raise ConfigError(f"unknown tiny model {self.policy.model!r}; expected one of {list(kinds.STOCK_NAMES)}")


def config_and_checkpoint(options: PolicyOptions) -> tuple[str, str]:
    """The openpi config name and checkpoint of a ``policy:checkpoint`` or ``policy:default``."""
    if isinstance(options.policy, Checkpoint):
        return options.policy.config, options.policy.dir
    return DEFAULT_CHECKPOINT[options.env]


def base_policy(options: PolicyOptions):
    """The openpi ``Policy`` (transforms included) that the monitored policy wraps."""
    if isinstance(options.policy, Tiny):
        from openpi_hooks.small_models import tiny

        return tiny.make_tiny_libero_policy(options.policy.model, seed=options.policy.seed,
                                            default_prompt=options.default_prompt)
    if isinstance(options.policy, Organism):
        from openpi_hooks.small_models import organism_checkpoint

        return organism_checkpoint.load_policy(options.policy.dir, step=options.policy.step, seed=options.policy.seed,
                                               default_prompt=options.default_prompt,
                                               norm_stats=options.policy.norm_stats)
    from openpi.policies import policy_config
    from openpi.shared import download
    from openpi.training import config as openpi_config

    name, ckpt = config_and_checkpoint(options)
    try:
        cfg = openpi_config.get_config(name)
    except ValueError as e:
        raise ConfigError(f"unknown openpi config {name!r}: {e}") from None
    local = download.maybe_download(str(ckpt))
    if (Path(local) / "model.safetensors").exists():
        raise ConfigError(
            f"{ckpt} is a PyTorch openpi checkpoint (model.safetensors); safe-jax hooks openpi's JAX models: "
            "serve the JAX checkpoint (params/) of the same model"
        )
    return policy_config.create_trained_policy(cfg, local, default_prompt=options.default_prompt)


def example_observation(options: PolicyOptions) -> dict | None:
    """An observation in the policy's input format for the self-check (openpi's make_*_example), or None."""
    if isinstance(options.policy, Tiny | Organism):
        from openpi_hooks.small_models import tiny

        default = "put the black bowl on the plate" if isinstance(options.policy, Tiny) else ORGANISM_EXAMPLE_PROMPT
        return tiny.libero_example(prompt=options.default_prompt or default)
    name = config_and_checkpoint(options)[0]
    from openpi.policies import aloha_policy, droid_policy, libero_policy

    for key, make in (("libero", libero_policy.make_libero_example), ("droid", droid_policy.make_droid_example),
                      ("aloha", aloha_policy.make_aloha_example)):
        if key in name:
            return make()
    return None


def build(options: PolicyOptions):
    """The monitored policy of ``options``: the detector (and its online band and drift alarm) loaded first, so a
    bad detector or α fails before the model loads."""
    from openpi_hooks.serving.policy import MonitoredPolicy  # openpi: after the options

    monitor = None
    if options.detector is not None:
        monitor = load_monitor(options.detector, alpha=options.alpha)  # an uncalibrated α: a CheckpointError, here
    online = None
    if options.online_state is not None:
        online = OnlineBand.open(options.online_state, monitor, gamma=options.online_gamma)
        logger.info("online calibration: %s", online.metadata())
    drift = None
    if options.drift_reference is not None:
        drift = DriftWatch.open(options.drift_state, options.drift_reference, monitor, delta=options.drift_delta)
        logger.info("drift alarm: %s", drift.status())
    return MonitoredPolicy(
        base_policy(options),
        monitor=monitor,
        features=options.features,
        on_monitor_error=options.on_monitor_error,
        num_samples=options.num_samples,
        sample_temperature=options.sample_temperature,
        entropy_vocab=options.entropy_vocab,
        episode_idle_s=options.episode_idle_s or None,
        online=online,
        on_flag=OnFlagConfig(mode=options.on_flag, candidates=options.candidates, rule=options.resample_rule),
        drift=drift,
    )
