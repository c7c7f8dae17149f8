"""``safe-jax`` subcommands as light records, and the core's own.

Each package declares its subcommands in the ``safe_jax.commands`` entry-point group
(pyproject.toml) as a :class:`Command`. A record names its code as ``"module:function"`` and
the top-level modules it needs, so the dispatcher (:mod:`safe_jax.commands.main`) can list and refuse
commands without importing them: importing a record's module must import neither openpi, nor
LIBERO, nor torch (this one imports only the standard library).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import importlib
import importlib.util
from typing import Any

ENTRY_POINT_GROUP = "safe_jax.commands"


@dataclasses.dataclass(frozen=True)
class Command:
    """One ``safe-jax <name>`` subcommand.

    ``target``'s function takes the arguments after the command name and returns either an
    ``int`` (the exit status) or anything else (a result for Python callers; exit status 0). It
    raises :class:`~safe_jax.shared.errors.SafeJaxError` for problems a user can fix."""

    name: str
    help: str
    """one line for ``safe-jax --help``"""
    target: str
    """``"package.module:function"``, imported only when the command runs"""
    requires: tuple[str, ...] = ()
    """top-level modules that must be importable (checked with ``importlib.util.find_spec``)"""
    extra: str | None = None
    """the ``pip install 'safe-jax[extra]'`` that provides them"""
    install_note: str = ""
    """what else to install beyond the extra (e.g. openpi itself)"""

    def missing(self) -> tuple[str, ...]:
        """The required modules that cannot be found here."""
        return tuple(m for m in self.requires if not _findable(m))

    def needs(self) -> str:
        """What to install to get this command, in words."""
        how = f"the {self.extra} extra: pip install 'safe-jax[{self.extra}]'" if self.extra else "extra packages"
        return how + (f" {self.install_note}" if self.install_note else "")

    def load(self) -> Callable[[Sequence[str]], Any]:
        module, _, function = self.target.partition(":")
        return getattr(importlib.import_module(module), function)


def _findable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a finder that refuses the name; a module with __spec__ None
        return False


TRAIN = Command("train", "train a detector on one task split, calibrate its CP band, save a checkpoint",
                "safe_jax.commands.train:main")
CALIBRATE = Command("calibrate", "(re)calibrate a detector's CP bands on successful rollouts",
                    "safe_jax.commands.calibrate:main")
EVALUATE = Command("evaluate", "the paper's protocol over task splits (or one checkpoint): metrics, table, plots",
                   "safe_jax.commands.evaluate:main")
DEMO = Command("demo", "train, calibrate and evaluate SAFE on the embedded default data, in minutes",
               "safe_jax.commands.demo:main")
BASELINES = Command("baselines", "every Table 1 baseline on a rollout store, as a report",
                    "safe_jax.commands.baselines:main")
MERGE = Command("merge", "join disjoint rollout stores (e.g. shards) into one", "safe_jax.commands.merge:main")
AUDIT = Command("audit", "is a deployment still the calibrated one? the drift alarm and the label-free success rate",
                "safe_jax.commands.audit:main")
ONLINE = Command("online", "replay a store as deployment streams: static vs online CP calibration",
                 "safe_jax.commands.online:main")
VIEW = Command("view", "stored rollouts as a Rerun recording: score vs the CP band, first flag, outcome, camera frames",
               "safe_jax.commands.view:main", requires=("rerun",), extra="rerun")
EXPORT = Command("export", "a rollout store as a LeRobot dataset (to fine-tune openpi on, or browse in LeRobot)",
                 "safe_jax.commands.export:main", requires=("pyarrow", "imageio", "imageio_ffmpeg"), extra="lerobot")
IMPORT_LEROBOT = Command("import-lerobot", "a LeRobot dataset (e.g. one `export` wrote) back into a rollout store",
                         "safe_jax.commands.import_lerobot:main", requires=("pyarrow", "imageio", "imageio_ffmpeg"),
                         extra="lerobot")

CORE = (TRAIN, CALIBRATE, EVALUATE, DEMO, BASELINES, MERGE, ONLINE, AUDIT)
