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
import logging
import os
from pathlib import Path
import socket
import sys

import tyro

from openpi_hooks.commands import SERVE
from openpi_hooks.serving import factory, rerun_log
from openpi_hooks.serving.api_key_file import read_api_key
from openpi_hooks.serving.factory import (  # noqa: F401  (serve's --env and policy sub-commands, named here too)
    DEFAULT_CHECKPOINT,
    Checkpoint,
    Default,
    EnvMode,
    Organism,
    Tiny,
)
from openpi_hooks.serving.recording import RECORD_DIR, has_records, recorder_observer
from openpi_hooks.serving.shutdown import GracefulShutdown
from safe_jax.commands import main as cli
from safe_jax.shared import checks, wire
from safe_jax.shared.errors import ConfigError, SafeJaxError

# The policy is built by openpi_hooks.serving.factory (one composition root for serve, the collector and the
# organism); the modules that import openpi are imported there, where it is built: the options are checked
# (one-line errors) before openpi and the model load.


class ServeError(SafeJaxError, RuntimeError):
    """The server cannot start (e.g. its port is taken)."""


API_KEY_ENV = wire.API_KEY_ENV


# the policy and its monitor (factory.PolicyOptions), then the server's options (no docstring: tyro would print it
# as the command's description)
@dataclasses.dataclass
class Args(factory.PolicyOptions):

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
    record: bool = False
    """record every call's inputs and outputs to ./policy_records (openpi's PolicyRecorder)"""
    rerun: str | None = None
    """log each call live to a Rerun viewer at this address (a local `rerun`: rerun+http://127.0.0.1:9876/proxy)"""
    rerun_save: Path | None = None
    """log each call to this Rerun .rrd file (refused if it exists); see openpi_hooks.serving.rerun_log"""
    skip_self_check: bool = False
    """serve without comparing the hooked actions to openpi's Policy.infer first (not recommended)"""
    shutdown_timeout_s: float = 5.0
    """on SIGTERM or SIGINT: seconds the calls in flight get for their reply, then every client gets a 1001 close
    frame (going away); the process exits within this + 1.5 s (Docker's stop grace is 10 s); a 2nd signal: at once"""

    def __post_init__(self):
        checks.port(self.port)
        checks.host(self.host)
        super().__post_init__()  # the policy's and the monitor's options
        if not self.max_message_mb > 0:
            raise ConfigError(f"--max-message-mb must be > 0, got {self.max_message_mb}")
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


def create_server(args: Args, policy=None):
    """The monitored policy, self-checked, behind a server configured by ``args`` (not yet serving)."""
    from openpi_hooks.serving import self_check
    from openpi_hooks.serving.server import MonitoredPolicyServer

    policy = factory.build(args) if policy is None else policy
    if args.skip_self_check:
        logging.warning("--skip-self-check: the hooked actions are not compared with openpi's Policy.infer")
        self_check.check_detector(policy)
    else:
        self_check.run(policy, factory.example_observation(args))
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
