"""The episode arrays (store keys, ``RolloutBatch.extras``) the baselines read, each named once.

The policy server's reply keys they are recorded from are :mod:`safe_jax.shared.wire`'s (e.g.
``wire.TOKEN_LOGPROB``, under its own name)."""

from __future__ import annotations

from safe_jax.rollouts.layout import ACTIONS_KEY, SAMPLES_KEY, STATE_KEY

STORE_TOKEN_LOGPROB, STORE_TOKEN_ENTROPY, STORE_TOKEN_MASK = "token/logprob", "token/entropy", "token/mask"
# the authors' token statistics (softmax over the FAST action-token ids only; see registry._token_score)
STORE_TOKEN_ACTION_TOP_LOGPROB, STORE_TOKEN_ACTION_ENTROPY = "token/action_top_logprob", "token/action_entropy"
STORE_SAMPLES, STORE_ACTIONS = SAMPLES_KEY, ACTIONS_KEY
# the end-effector position at each call (FIPER's ACE integrates the chunk's OSC deltas from it): the robot state
# the policy was sent (new collections; LIBERO: position first), else the collector's privileged record
STORE_STATE, STORE_EEF_POS = STATE_KEY, "privileged/eef_pos"
BASELINE_EXTRAS = (STORE_TOKEN_LOGPROB, STORE_TOKEN_ENTROPY, STORE_TOKEN_MASK, STORE_TOKEN_ACTION_TOP_LOGPROB,
                   STORE_TOKEN_ACTION_ENTROPY, STORE_SAMPLES, STORE_ACTIONS, STORE_STATE, STORE_EEF_POS)
