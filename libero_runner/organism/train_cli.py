"""``safe-jax organism train``: behaviour-clone the small π0 on the successful demos of the seen tasks.

Its options are the library's own configs (:class:`~openpi_hooks.small_models.organism_model.ModelSpec`,
:class:`~libero_runner.organism.train.OptimConfig`) with their field names as flags, so a new
field appears on the command line without a second copy. Its own module because those configs
import openpi: the other stages and ``organism --help`` stay light.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import json
import logging
from pathlib import Path
import sys
from typing import Annotated

import numpy as np
import tyro

from libero_runner.organism import train as _train
from libero_runner.organism.cli import EXIT_INTERRUPTED, StopFlag, setup_logging, show_bar
from libero_runner.organism.train import OptimConfig
from libero_runner.sim import suites
from openpi_hooks.small_models.organism_model import ModelSpec
from safe_jax.shared import checks

log = logging.getLogger("organism")


@dataclasses.dataclass(frozen=True)
class Train:
    """Behaviour-clone the small π0 on the successful demos of the seen tasks."""

    demos: Path
    out: Path
    tasks: str = "0-6"
    """seen tasks: only their successful demos are used"""
    suite: str = "libero_object"
    save_every: int = 250
    log_every: int = 25
    log: Path | None = None
    model: Annotated[ModelSpec, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=ModelSpec)
    optim: Annotated[OptimConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=OptimConfig)

    def __post_init__(self):
        o = self.optim
        checks.at_least(o.batch_size, 1, name="--batch-size")
        checks.at_least(o.num_steps, 1, name="--num-steps")
        checks.grid((o.peak_lr,), name="--peak-lr", warn_above=checks.ABSURD_LR)
        checks.at_least(o.warmup_steps, 0, name="--warmup-steps")
        checks.seed(o.seed)
        checks.at_least(self.save_every, 1, name="--save-every")
        checks.at_least(self.log_every, 1, name="--log-every")
        checks.at_least(self.model.action_horizon, 1, name="--action-horizon")


def run(args: Train) -> int:
    setup_logging(args.log)
    tasks = tuple(suites.parse_range(args.tasks, len(suites.suite_tasks(args.suite)), "task"))
    with StopFlag() as stop:
        res = _train.train(store=args.demos, out=args.out, tasks=tasks, spec=args.model, optim=args.optim,
                           suite=args.suite, save_every=args.save_every, log_every=args.log_every,
                           progress=show_bar(), should_stop=stop)
    if res.step_times_s:
        steady = res.step_times_s[1:] or res.step_times_s
        log.info("ran %d steps to step %d: median %.3f s/step after the first (compile) step of %.1f s; "
                 "%d samples from %d demos; %d parameters (%d trained)", len(res.step_times_s), res.step,
                 float(np.median(steady)), res.step_times_s[0], res.num_samples, res.num_demos, res.num_params,
                 res.num_trainable)
    last = res.losses[-1] if res.losses else None
    print(json.dumps({"step": res.step, "last_loss": last, "out": str(args.out)}), file=sys.stderr)
    return EXIT_INTERRUPTED if stop() else 0


def main(argv: Sequence[str]) -> int:
    return run(tyro.cli(Train, args=list(argv), prog="safe-jax organism train"))
