"""`safe-jax serve`: an openpi policy server whose replies also carry SAFE's failure score.

Mirrors openpi's ``scripts/serve_policy.py`` (same policy sub-commands and flags), plus the monitor:

    safe-jax serve policy:checkpoint --policy.config pi0_libero --policy.dir CKPT --detector DETECTOR_CKPT
    safe-jax serve --env LIBERO                          # openpi's default checkpoint for the env (pi05_libero)
    safe-jax serve policy:tiny --policy.model pi05        # random-weight tiny model (tests, demos)
    safe-jax serve policy:organism --policy.dir organisms/pi0_fast   # a model organism trained here
    python -m openpi_hooks.serving.serve ...                      # the same without the safe-jax entry point

Bad options (a port outside 0..65535, a host that does not resolve, an α outside (0, 1) or not
calibrated in the detector, an unknown openpi config) are one-line errors before the policy loads.

SIGTERM (what Docker, systemd and Kubernetes send) and SIGINT stop it gracefully: the calls in flight are
answered, every client gets a 1001 close frame, within ``--shutdown-timeout-s`` (:mod:`openpi_hooks.serving.shutdown`).

Without ``--detector`` the server runs in collection mode: it emits the configured features
(``--features``) when a client asks (``safe/return_features``), and no score.

Before serving it runs the self-check of :mod:`openpi_hooks.serving.self_check` (the detector fits the
policy; the hooked sampler's actions equal openpi's ``Policy.infer`` on an example observation of
the policy's environment) and refuses to start, one line, if it fails. Parity with upstream
openpi's ``scripts/serve_policy.py``: the same ``--env`` choices and default checkpoints (π0.5 for
ALOHA, DROID, LIBERO), default ``--env ALOHA_SIM``, ``--record`` (openpi's ``PolicyRecorder``).
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import enum
import logging
import os
from pathlib import Path
import socket
import sys
from typing import Literal

import tyro

from openpi_hooks.commands import SERVE
from openpi_hooks.models import kinds
from openpi_hooks.serving import rerun_log
from openpi_hooks.serving.api_key_file import read_api_key
from openpi_hooks.serving.drift_watch import DriftWatch
from openpi_hooks.serving.on_flag import OnFlagConfig, check_options
from openpi_hooks.serving.online_band import OnlineBand
from openpi_hooks.serving.recording import RECORD_DIR, has_records, recorder_observer
from openpi_hooks.serving.shutdown import GracefulShutdown
from safe_jax.commands import main as cli
from safe_jax.method.monitor import load_monitor
from safe_jax.shared import checks, wire
from safe_jax.shared.acting_options import DEFAULT_RULE, OnFlag, ResampleRule
from safe_jax.shared.errors import ConfigError, SafeJaxError

# The modules that import openpi are imported where they are used: the options are checked (one-line
# errors) before openpi and the model load.


class ServeError(SafeJaxError, RuntimeError):
    """The server cannot start (e.g. its port is taken)."""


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


ORGANISM_EXAMPLE_PROMPT = "pick up the alphabet soup and place it in the basket"  # a task the organisms were taught


# upstream serve_policy.py's defaults per environment (config name, checkpoint), as of 2026-06
DEFAULT_CHECKPOINT = {
    EnvMode.ALOHA: ("pi05_aloha", "gs://openpi-assets/checkpoints/pi05_base"),
    EnvMode.ALOHA_SIM: ("pi0_aloha_sim", "gs://openpi-assets/checkpoints/pi0_aloha_sim"),
    EnvMode.DROID: ("pi05_droid", "gs://openpi-assets/checkpoints/pi05_droid"),
    EnvMode.LIBERO: ("pi05_libero", "gs://openpi-assets/checkpoints/pi05_libero"),
}
API_KEY_ENV = wire.API_KEY_ENV


@dataclasses.dataclass
class Args:
    env: EnvMode = EnvMode.ALOHA_SIM
    """environment whose default checkpoint `policy:default` serves (and whose example the self-check uses)"""
    default_prompt: str | None = None
    """prompt used when an observation carries none"""
    port: int = 8000
    """port to serve on (0: any free port)"""
    host: str = "0.0.0.0"
    """address to bind; 0.0.0.0 (openpi's default) is every interface: set --api-key when others can reach it"""
    api_key: str | None = None
    """require `Authorization: Api-Key <key>` (openpi_client's api_key=); default: $SAFE_JAX_API_KEY if set.
    A key given here shows in `ps` to every user of the machine: prefer --api-key-file"""
    api_key_file: Path | None = None
    """read the API key from this file (one trailing newline stripped); unlike --api-key it does not show in `ps`"""
    max_message_mb: float = 16.0
    """largest request frame accepted (MB); the largest openpi observation (4 cameras 480x640) is ~4 MB"""
    episode_idle_s: float = 5.0
    """a gap longer than this between a reply and the next request starts a new monitor episode (0: never);
    5 s sits between the gaps of openpi's LIBERO example within an episode and at an env reset
    (openpi_hooks.serving.episodes)"""
    record: bool = False
    """record every call's inputs and outputs to ./policy_records (openpi's PolicyRecorder)"""
    rerun: str | None = None
    """log each call live to a Rerun viewer at this address (a local `rerun`: rerun+http://127.0.0.1:9876/proxy)"""
    rerun_save: Path | None = None
    """log each call to this Rerun .rrd file (refused if it exists); see openpi_hooks.serving.rerun_log"""
    skip_self_check: bool = False
    """serve without comparing the hooked actions to openpi's Policy.infer first (not recommended)"""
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
    shutdown_timeout_s: float = 5.0
    """on SIGTERM or SIGINT: seconds the calls in flight get for their reply, then every client gets a 1001 close
    frame (going away); the process exits within this + 1.5 s (Docker's stop grace is 10 s); a 2nd signal: at once"""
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
    policy: Checkpoint | Default | Tiny | Organism = dataclasses.field(default_factory=Default)

    def __post_init__(self):
        checks.port(self.port)
        checks.host(self.host)
        if self.alpha is not None:
            checks.alpha(self.alpha)  # calibrated in the detector: load_monitor checks, before the policy loads
        checks.at_least(self.num_samples, 0, name="--num-samples")
        check_options(self.on_flag, self.candidates, self.resample_rule, has_detector=self.detector is not None)
        if not self.sample_temperature >= 0:
            raise ConfigError(f"--sample-temperature must be >= 0, got {self.sample_temperature}")
        if not self.max_message_mb > 0:
            raise ConfigError(f"--max-message-mb must be > 0, got {self.max_message_mb}")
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
        if self.api_key_file is not None:
            if self.api_key is not None:
                raise ConfigError("give --api-key or --api-key-file, not both")
            self.api_key = read_api_key(self.api_key_file)
        if self.api_key is None:
            self.api_key = os.environ.get(API_KEY_ENV) or None
        if not self.shutdown_timeout_s > 0:
            raise ConfigError(f"--shutdown-timeout-s must be > 0, got {self.shutdown_timeout_s}")
        if self.record and has_records(RECORD_DIR):
            raise ConfigError(f"--record: {RECORD_DIR}/ already holds step_*.npy records, which openpi's recorder "
                              "would overwrite; move them away first")
        if self.rerun_save is not None and self.rerun_save.exists():
            raise ConfigError(f"--rerun-save {self.rerun_save} exists; move it away or choose another file")


def create_base_policy(args: Args):
    """The openpi ``Policy`` (transforms included) that the monitored policy wraps."""
    if isinstance(args.policy, Tiny):
        from openpi_hooks.small_models import tiny

        return tiny.make_tiny_libero_policy(args.policy.model, seed=args.policy.seed,
                                            default_prompt=args.default_prompt)
    if isinstance(args.policy, Organism):
        from openpi_hooks.small_models import organism_checkpoint

        return organism_checkpoint.load_policy(args.policy.dir, seed=args.policy.seed,
                                               default_prompt=args.default_prompt)
    from openpi.policies import policy_config
    from openpi.training import config as openpi_config

    name, ckpt = config_and_checkpoint(args)
    try:
        cfg = openpi_config.get_config(name)
    except ValueError as e:
        raise ConfigError(f"unknown openpi config {name!r}: {e}") from None
    from openpi.shared import download

    local = download.maybe_download(str(ckpt))
    if (Path(local) / "model.safetensors").exists():
        raise ConfigError(
            f"{ckpt} is a PyTorch openpi checkpoint (model.safetensors); safe-jax hooks openpi's JAX models: "
            "serve the JAX checkpoint (params/) of the same model"
        )
    return policy_config.create_trained_policy(cfg, local, default_prompt=args.default_prompt)


def config_and_checkpoint(args: Args) -> tuple[str, str]:
    if isinstance(args.policy, Checkpoint):
        return args.policy.config, args.policy.dir
    return DEFAULT_CHECKPOINT[args.env]


def example_observation(args: Args) -> dict | None:
    """An observation in the policy's input format for the self-check (openpi's make_*_example), or None."""
    if isinstance(args.policy, Tiny):
        from openpi_hooks.small_models import tiny

        return tiny.libero_example(prompt=args.default_prompt or "put the black bowl on the plate")
    if isinstance(args.policy, Organism):
        from openpi_hooks.small_models import tiny

        return tiny.libero_example(prompt=args.default_prompt or ORGANISM_EXAMPLE_PROMPT)
    name = config_and_checkpoint(args)[0]
    from openpi.policies import aloha_policy, droid_policy, libero_policy

    for key, make in (("libero", libero_policy.make_libero_example), ("droid", droid_policy.make_droid_example),
                      ("aloha", aloha_policy.make_aloha_example)):
        if key in name:
            return make()
    return None


def create_policy(args: Args):
    from openpi_hooks.serving.policy import MonitoredPolicy

    monitor = None
    if args.detector is not None:
        monitor = load_monitor(args.detector, alpha=args.alpha)  # an uncalibrated α: a CheckpointError, here
    online = None
    if args.online_state is not None:
        online = OnlineBand.open(args.online_state, monitor, gamma=args.online_gamma)
        logging.info("online calibration: %s", online.metadata())
    drift = None
    if args.drift_reference is not None:
        drift = DriftWatch.open(args.drift_state, args.drift_reference, monitor, delta=args.drift_delta)
        logging.info("drift alarm: %s", drift.status())
    return MonitoredPolicy(
        create_base_policy(args),
        monitor=monitor,
        features=args.features,
        on_monitor_error=args.on_monitor_error,
        num_samples=args.num_samples,
        sample_temperature=args.sample_temperature,
        entropy_vocab=args.entropy_vocab,
        episode_idle_s=args.episode_idle_s or None,
        online=online,
        on_flag=OnFlagConfig(mode=args.on_flag, candidates=args.candidates, rule=args.resample_rule),
        drift=drift,
    )


def create_server(args: Args, policy=None):
    """The monitored policy, self-checked, behind a server configured by ``args`` (not yet serving)."""
    from openpi_hooks.serving import self_check
    from openpi_hooks.serving.server import MonitoredPolicyServer

    policy = create_policy(args) if policy is None else policy
    if args.skip_self_check:
        logging.warning("--skip-self-check: the hooked actions are not compared with openpi's Policy.infer")
        self_check.check_detector(policy)
    else:
        self_check.run(policy, example_observation(args))
    server = MonitoredPolicyServer(policy, host=args.host, port=args.port, api_key=args.api_key,
                                   max_message_mb=args.max_message_mb)
    if args.record:
        server.add_observer(recorder_observer())
    return server


def serve(args: Args) -> None:
    server = create_server(args)
    rerun = rerun_log.attach(server, addr=args.rerun, save=args.rerun_save)  # None without --rerun(-save)
    logging.info("creating server (host: %s, ip: %s)", socket.gethostname(), _local_ip())
    with GracefulShutdown(server, timeout_s=args.shutdown_timeout_s) as stop:  # SIGTERM, SIGINT: drain, 1001
        try:
            server.serve_forever()
        except OSError as e:  # binding: the port is taken, or the address is not this machine's
            raise ServeError(f"cannot serve on {args.host}:{args.port}: {e.strerror or e}") from e
        finally:
            left = stop.time_left()  # None: no signal, so no deadline
            if left is not None:  # the last replies' observers (Rerun, --record) may still be queued
                server.wait_observers(left / 2)
            if rerun is not None and left is None:
                rerun.close()  # log what is queued, flush the sinks
            elif rerun is not None:
                rerun.close(timeout_s=left / 4)  # its thread's join and the flush: left / 4 each
    stop.finish()  # after a signal: exits (see openpi_hooks.serving.shutdown)


def _local_ip() -> str:
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return "unknown"


def run(argv: Sequence[str]) -> None:
    """``safe-jax serve ...``: serves until stopped; raises the project's errors."""
    args = tyro.cli(Args, args=list(argv), prog="safe-jax serve")
    logging.basicConfig(level=logging.INFO, force=True)
    serve(args)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m openpi_hooks.serving.serve ...``: what ``safe-jax serve ...`` does (one-line errors, exit 1)."""
    return cli.entry(["serve", *(sys.argv[1:] if argv is None else argv)], commands={"serve": SERVE})


if __name__ == "__main__":
    sys.exit(main())
