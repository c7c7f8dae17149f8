"""safe-jax's core, pure JAX / Flax / numpy: detectors, conformal bands, the protocol, metrics, baselines and
the CLI (importing it imports nothing)."""
