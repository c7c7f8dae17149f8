"""End to end on the real simulator: the collector CLI on libero_10, killed and resumed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("libero")
pytestmark = pytest.mark.libero

from safe_jax import store  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "libero_runner.cli", "collect", "--suite", "libero_10", "--policy", "random",
       "--tasks", "0", "--episodes", "0-2", "--max-steps", "5", "--quiet"]


def _contents(root):
    out = {}
    for rec in store.read_manifest(root):
        _, arrays = store.read_episode(Path(root) / "episodes" / f"{rec['key']}.npz")
        out[rec["key"]] = (rec["success"], rec["error"], arrays)
    return out


@pytest.mark.slow
def test_kill9_mid_collection_then_resume_matches_uninterrupted_run_on_libero(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    ref, out = tmp_path / "ref", tmp_path / "killed"
    r = subprocess.run([*CLI, "--out", str(ref)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    proc = subprocess.Popen([*CLI, "--out", str(out)], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list(out.glob("episodes/*.npz")):
        assert proc.poll() is None and time.monotonic() < deadline, "no episode finished"
        time.sleep(0.1)
    time.sleep(1.0)  # inside the second episode (each takes several seconds: reset rebuilds the sim)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert len(list((out / "episodes").glob("*.npz"))) < 3, "the kill must land mid-collection"
    assert [p.name for p in (out / "episodes").iterdir() if not p.name.endswith(".npz")] == []
    r = subprocess.run([*CLI, "--out", str(out)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    a, b = _contents(ref), _contents(out)
    assert sorted(a) == sorted(b) == ["task000_ep0000", "task000_ep0001", "task000_ep0002"]
    for k in a:  # same physics, same seeded actions: the same episode, bit for bit
        assert a[k][:2] == b[k][:2]
        assert sorted(a[k][2]) == sorted(b[k][2])
        for name in a[k][2]:
            np.testing.assert_array_equal(a[k][2][name], b[k][2][name], err_msg=f"{k}:{name}")
