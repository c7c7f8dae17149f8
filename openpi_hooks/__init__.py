"""openpi integration of safe-jax: last-layer features from π0 / π0.5 / π0-FAST and a monitored policy server.

Modules (import what you need; each pulls in openpi):

- ``openpi_hooks.models.pi0_features.sample_actions_with_features(model, rng, obs, *, num_steps=10, noise=None)``
- ``openpi_hooks.models.pi0_fast_features.sample_actions_with_features(model, rng, obs, *, max_decoding_steps=256,
  temperature=0.0, entropy_vocab=None)``
- ``openpi_hooks.models.kinds``: one adapter per openpi model kind (``for_model``, ``get``, ``register``): every
  kind-specific choice of the hooks (imports neither openpi nor JAX)
- ``openpi_hooks.models.features``: ``FeatureSet``, ``aggregate``, ``sample_k`` (on-device aggregation, K samples)
- ``openpi_hooks.models.openpi_policy``: openpi's ``Policy`` parts and sampling key (its private attributes: only here)
- ``openpi_hooks.serving.policy.MonitoredPolicy(policy, *, monitor=None, features=None, on_monitor_error="flag",
  num_samples=0, ...)`` with ``.infer(obs, *, session=None)``; its parts: ``fused_step`` (the jitted call),
  ``request_checks``, ``episodes`` (``Session``, episode boundaries), ``online_episodes`` (online calibration),
  ``replies``, ``sampler_check``
- ``openpi_hooks.serving.factory.build(PolicyOptions(...))``: a monitored policy (checkpoint, default, tiny,
  organism) from one options value, as ``serve``, ``collect`` and the organism build theirs
- ``openpi_hooks.serving.server.MonitoredPolicyServer`` / ``serve_in_thread``;
  ``openpi_hooks.serving.serve.main(argv)`` (CLI);
  ``openpi_hooks.serving.self_check`` (what ``serve`` verifies before it listens)
- ``openpi_hooks.serving.client.MonitoredClientPolicy``: openpi's client whose ``reset()`` starts a monitor episode
  (needs only ``openpi_client``, no openpi)
- ``openpi_hooks.small_models``: small models of the real openpi classes built here: ``tiny`` (random
  weights: tests, ``policy:tiny``), ``siglip_variant`` (π0 with a small SigLIP), ``local_tokenizer`` and
  ``fast_codec`` (no download), and the trained model organism (``organism_model``, ``organism_checkpoint``:
  ``policy:organism``)
- the ``safe/*`` keys of requests, replies and metadata: :mod:`safe_jax.shared.wire`
"""
