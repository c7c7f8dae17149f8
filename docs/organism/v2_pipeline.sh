#!/bin/bash
# Organism v2: merge demos -> train 6000 steps -> rollouts (base + LIBERO-PRO variants) in 2 shards.
set -u
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}  # from the repo root, venv active
R=runs/organism
stamp() { echo "$(date -u +%FT%T) $*" >> $R/pipeline.log; }
stamp "waiting for demos"
while pgrep -f "organism demos" >/dev/null; do sleep 10; done
stamp "demos done"
if [ ! -d $R/demos ]; then safe-jax merge $R/demos_a $R/demos_b --out $R/demos >> $R/pipeline.log 2>&1 || { stamp "merge failed"; exit 1; }; fi
stamp "train start"
safe-jax organism train --demos $R/demos --out $R/pi0 --tasks 0-6 --num-steps 6000 --log $R/train.log > $R/train.out 2>&1 || { stamp "train failed rc=$?"; exit 1; }
stamp "train done"
A="hori=first,diff=first hori=first,diff=last hori=first,diff=first_last hori=last,diff=first hori=last,diff=last hori=last,diff=first_last hori=first_last,diff=first hori=first_last,diff=last hori=first_last,diff=first_last hori=mean,diff=last"
F="--features"; for a in $A; do F="$F pi0/pre_velocity:$a"; done
roll() { # out suite tasks episodes
  stamp "rollouts $1 start"
  safe-jax organism rollouts --policy $R/pi0 --out $R/v2/$1 --suite $2 --tasks $3 --episodes $4 $F --quiet --log $R/v2/$1.log > $R/v2/$1.out 2>&1
  stamp "rollouts $1 rc=$?"
}
( roll base_a libero_object 0-3 20-39; roll swap libero_object_swap 0-9 0-3; roll temp_x0.3 libero_object_temp_x0.3 0-9 0-3 ) &
( roll base_b libero_object 4-6 20-39; roll base_c libero_object 7-9 20-29; roll lan libero_object_lan 0-9 0-3; roll with_mug libero_object_with_mug 0-9 0-3 ) &
wait
stamp "all rollouts done"
