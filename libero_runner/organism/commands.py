"""The model organism's ``safe-jax`` subcommand (registered in pyproject.toml); imports neither
openpi nor LIBERO."""

from safe_jax.commands import Command

ORGANISM = Command(
    "organism",
    "the model organism's stages: expert | demos | train | compact | rollouts | summary | pipeline",
    "libero_runner.organism.cli:run",
    requires=("openpi", "libero", "robosuite", "mujoco"),
    extra="openpi,libero",
    install_note="plus openpi itself (installed separately, see the README)",
)
