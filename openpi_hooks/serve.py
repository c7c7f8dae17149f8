"""`safe-jax serve`: an openpi policy server whose replies also carry SAFE's failure score.

Mirrors openpi's ``scripts/serve_policy.py`` (same policy sub-commands and flags), plus the monitor:

    safe-jax serve policy:checkpoint --policy.config pi0_libero --policy.dir CKPT --detector DETECTOR_CKPT
    safe-jax serve --env LIBERO                          # openpi's default checkpoint for the env
    safe-jax serve policy:tiny --policy.model pi0         # random-weight tiny model (tests, demos)
    python -m openpi_hooks.serve ...                      # the same without the safe-jax entry point

Bad options (a port outside 0..65535, a host that does not resolve, an α outside (0, 1) or not
calibrated in the detector, an unknown openpi config) are one-line errors before the policy loads.

Without ``--detector`` the server runs in collection mode: it emits the configured features
(``--features``) when a client asks (``safe/return_features``), and no score.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import enum
import logging
from pathlib import Path
import socket
import sys
from typing import Literal

import tyro

from safe_jax import checks
from safe_jax.errors import ConfigError, SafeJaxError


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

    model: Literal["pi0", "pi05", "pi0_fast"] = "pi0"
    seed: int = 0


# openpi's published defaults per environment (config name, checkpoint)
DEFAULT_CHECKPOINT = {
    EnvMode.ALOHA: ("pi0_aloha", "gs://openpi-assets/checkpoints/pi0_base"),
    EnvMode.ALOHA_SIM: ("pi0_aloha_sim", "gs://openpi-assets/checkpoints/pi0_aloha_sim"),
    EnvMode.DROID: ("pi0_fast_droid", "gs://openpi-assets/checkpoints/pi0_fast_droid"),
    EnvMode.LIBERO: ("pi0_fast_libero", "gs://openpi-assets/checkpoints/pi0_fast_libero"),
}


@dataclasses.dataclass
class Args:
    env: EnvMode = EnvMode.LIBERO
    """environment whose default checkpoint `policy:default` serves"""
    default_prompt: str | None = None
    """prompt used when an observation carries none"""
    port: int = 8000
    """port to serve on (0: any free port)"""
    host: str = "0.0.0.0"
    detector: Path | None = None
    """SAFE detector checkpoint (from `safe-jax train`); omit for collection mode (features only)"""
    alpha: float | None = None
    """CP significance level (default: the checkpoint's)"""
    on_monitor_error: Literal["flag", "ignore"] = "flag"
    """what `safe/flag` says when the detector cannot run (NaN feature, mismatched detector)"""
    features: tuple[str, ...] | None = None
    """aggregated features to emit, e.g. 'pi0/pre_velocity:hori=mean,diff=last' (default: per model)"""
    num_samples: int = 0
    """extra action samples per call for the sample-consistency baselines (safe/samples/actions)"""
    sample_temperature: float = 1.0
    """π0-FAST decoding temperature of the extra samples"""
    entropy_vocab: Literal["full", "action"] = "full"
    """π0-FAST token entropy over the full vocabulary or only the FAST action tokens"""
    policy: Checkpoint | Default | Tiny = dataclasses.field(default_factory=Default)

    def __post_init__(self):
        checks.port(self.port)
        checks.host(self.host)
        if self.alpha is not None:
            checks.alpha(self.alpha)  # calibrated in the detector: load_monitor checks, before the policy loads
        checks.at_least(self.num_samples, 0, name="--num-samples")
        if not self.sample_temperature >= 0:
            raise ConfigError(f"--sample-temperature must be >= 0, got {self.sample_temperature}")


def create_base_policy(args: Args):
    """The openpi ``Policy`` (transforms included) that the monitored policy wraps."""
    if isinstance(args.policy, Tiny):
        from openpi_hooks import tiny

        return tiny.make_tiny_libero_policy(args.policy.model, seed=args.policy.seed,
                                            default_prompt=args.default_prompt)
    from openpi.policies import policy_config
    from openpi.training import config as openpi_config

    if isinstance(args.policy, Checkpoint):
        name, ckpt = args.policy.config, args.policy.dir
    else:
        name, ckpt = DEFAULT_CHECKPOINT[args.env]
    try:
        cfg = openpi_config.get_config(name)
    except ValueError as e:
        raise ConfigError(f"unknown openpi config {name!r}: {e}") from None
    return policy_config.create_trained_policy(cfg, ckpt, default_prompt=args.default_prompt)


def create_policy(args: Args):
    from openpi_hooks.policy import MonitoredPolicy

    monitor = None
    if args.detector is not None:
        from safe_jax.monitor import load_monitor

        monitor = load_monitor(args.detector, alpha=args.alpha)  # an uncalibrated α: a CheckpointError, here
    return MonitoredPolicy(
        create_base_policy(args),
        monitor=monitor,
        features=args.features,
        on_monitor_error=args.on_monitor_error,
        num_samples=args.num_samples,
        sample_temperature=args.sample_temperature,
        entropy_vocab=args.entropy_vocab,
    )


def serve(args: Args) -> None:
    from openpi_hooks.server import MonitoredPolicyServer

    policy = create_policy(args)
    logging.info("creating server (host: %s, ip: %s)", socket.gethostname(), _local_ip())
    try:
        MonitoredPolicyServer(policy, host=args.host, port=args.port).serve_forever()
    except OSError as e:  # binding: the port is taken, or the address is not this machine's
        raise ServeError(f"cannot serve on {args.host}:{args.port}: {e.strerror or e}") from e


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
    """``python -m openpi_hooks.serve ...``: what ``safe-jax serve ...`` does (one-line errors, exit 1)."""
    from openpi_hooks.commands import SERVE
    from safe_jax import cli

    return cli.entry(["serve", *(sys.argv[1:] if argv is None else argv)], commands={"serve": SERVE})


if __name__ == "__main__":
    sys.exit(main())
