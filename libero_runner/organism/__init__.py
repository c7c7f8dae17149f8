"""A GPU-free model organism: a small real openpi π0 trained here by behaviour cloning of a
scripted LIBERO expert, so that its rollouts succeed sometimes and fail sometimes.

Stages (``safe-jax organism ...``, see :mod:`libero_runner.organism.cli`):
``expert`` (measure the expert, no cameras), ``demos`` (record expert demonstrations in
openpi's LIBERO observation format), ``train`` (behaviour cloning with ``Pi0.compute_loss``),
``rollouts`` (the trained π0 through openpi_hooks' feature-emitting policy and the runner, into a
rollout store).
"""
