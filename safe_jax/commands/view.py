"""The ``safe-jax view`` record (registered in pyproject.toml): only the standard library here, so
listing commands imports neither rerun nor tyro; the command itself is :mod:`safe_jax.commands.view_cli`."""

from safe_jax.commands import Command

VIEW = Command(
    "view",
    "stored rollouts as a Rerun recording: score vs the CP band, first flag, outcome, camera frames",
    "safe_jax.commands.view_cli:main",
    requires=("rerun",),
    extra="rerun",
)
