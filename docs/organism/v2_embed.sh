#!/bin/bash
# Build the v2 embedded default (base store + LIBERO-PRO variant stores, one aggregation) from runs/organism/v2.
set -eu
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}  # from the repo root, venv active
V=runs/organism/v2; D=safe_jax/data
F='pi0/pre_velocity:hori=first,diff=last'
mkdir -p runs/organism/v2_embed/default_shift
safe-jax merge $V/base_a $V/base_b $V/base_c --out runs/organism/v2_embed/default_store --features "$F"
for v in swap temp_x0.3 with_mug; do  # lan (1.3 MB) stays out: the embedded default keeps under 10 MB
  safe-jax merge $V/$v --out runs/organism/v2_embed/default_shift/libero_object_$v --features "$F"
done
du -sh runs/organism/v2_embed/*  # then copy default_store and default_shift into safe_jax/data/
