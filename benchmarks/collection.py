"""Collection throughput on the real simulator: what rendering costs, and what skipping it saves.

    python -m benchmarks.collection --suite libero_10 --task 0 --max-steps 520 --out runs/bench_collection

Measures env creation, reset (+ set_init_state), one step with and without the two cameras, and
one whole episode (openpi's protocol, a cheap random policy) rendered every step vs only at the
policy's query steps. Writes ``collection.json`` and ``collection.md`` with the machine description.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time
from pathlib import Path

import tyro

from benchmarks import common


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench_collection")
    suite: str = "libero_10"
    task: int = 0
    init_state: int = 0
    max_steps: int = 520
    """Policy steps of the timed episode (libero_10's full budget is 520)."""
    step_samples: int = 20
    """Steps timed for each of the with/without-rendering step costs."""
    resets: int = 2


def machine() -> dict:
    info = common.machine()
    info["affinity_cores"] = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    info["mujoco_gl"] = os.environ.get("MUJOCO_GL")
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return info


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def run(args: Args) -> dict:
    from libero_runner.env import DUMMY_ACTION, LiberoEnv
    from libero_runner.policies import RandomPolicy
    from libero_runner.rollout import Protocol, run_episode
    from libero_runner.suites import suite_tasks

    info = machine()
    task = suite_tasks(args.suite)[args.task]
    create_s, env = timed(lambda: LiberoEnv(task))
    try:
        reset_s = [timed(lambda: env.reset(args.init_state))[0] for _ in range(args.resets)]
        step = {}
        for render in (False, True):
            ts = [timed(lambda: env.step(DUMMY_ACTION, render=render))[0] for _ in range(args.step_samples)]
            step[render] = statistics.median(ts)
        protocol = Protocol(max_steps=args.max_steps)
        episodes = {}
        for mode, every in (("render_all", True), ("render_query_steps", False)):
            env.render_every_step = every
            before = env.render_count
            wall, res = timed(
                lambda: run_episode(env, RandomPolicy(), prompt=task.instruction, init_state_index=args.init_state,
                                    protocol=protocol, episode_id=f"bench-{mode}")
            )
            if res.meta["error"]:
                raise RuntimeError(f"benchmark episode failed: {res.meta['error']}")
            episodes[mode] = {
                "wall_s": round(wall, 2),
                "env_steps": res.meta["num_env_steps"],
                "policy_calls": int(res.arrays["env_step"].shape[0]),
                "camera_renders": env.render_count - before,
                "env_steps_per_s": round(res.meta["num_env_steps"] / wall, 2),
            }
        env.render_every_step = False
    finally:
        env.close()
    result = {
        "machine": info,
        "args": {k: str(v) for k, v in dataclasses.asdict(args).items()},
        "task": {"suite": args.suite, "task_id": args.task, "instruction": task.instruction},
        "env_create_s": round(create_s, 2),
        "reset_s_median": round(statistics.median(reset_s), 2),
        "step_no_render_ms": round(1000 * step[False], 1),
        "step_render_ms": round(1000 * step[True], 1),
        "episodes": episodes,
        "episode_speedup": round(episodes["render_all"]["wall_s"] / episodes["render_query_steps"]["wall_s"], 2),
    }
    return result


def markdown(r: dict) -> str:
    m, e = r["machine"], r["episodes"]
    lines = [
        "# Collection throughput (real LIBERO simulator, CPU rendering)",
        "",
        f"Machine: {m['cpu_model']}, {m['cores']} cores (affinity {m['affinity_cores']}), load {m['load_avg_1m']:.2f} "
        f"at start; Python {m['python']}, MuJoCo {m.get('mujoco')}, MUJOCO_GL={m['mujoco_gl']}.",
        f"Task: {r['task']['suite']} task {r['task']['task_id']} ({r['task']['instruction']}), "
        f"max_steps {r['args']['max_steps']}, two 256x256 cameras.",
        "",
        "| what | value |",
        "|---|---|",
        f"| env create | {r['env_create_s']} s |",
        f"| reset + set_init_state (median) | {r['reset_s_median']} s |",
        f"| step, no rendering (median) | {r['step_no_render_ms']} ms |",
        f"| step, both cameras rendered (median) | {r['step_render_ms']} ms |",
        "",
        "| episode | wall | env steps | policy calls | camera renders | env steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for mode, v in e.items():
        lines.append(
            f"| {mode} | {v['wall_s']} s | {v['env_steps']} | {v['policy_calls']} | {v['camera_renders']} | {v['env_steps_per_s']} |"
        )
    lines += ["", f"Episode speed-up from rendering only at query steps: **{r['episode_speedup']}x** (reset included).", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    args = tyro.cli(Args, args=argv)
    r = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "collection.json").write_text(json.dumps(r, indent=2))
    md = markdown(r)
    (args.out / "collection.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
