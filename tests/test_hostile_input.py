"""Hostile files and careless outputs: every case is one line on stderr (no traceback), a non-zero
exit, nothing under the test's directory changed (every file hashed before and after), and no hang
(each test has a timeout). Reading never blocks on a FIFO or a device, never parses JSON nested
beyond the cap, never takes a complex or string array for a feature; writing never goes into a
directory of another kind, and a read-only or full file system is one line naming the path.

Cases already covered elsewhere (not repeated here): path-like keys, symlinked episodes outside the
store, zip bombs, malformed manifest lines and ``__meta__`` (tests/test_data_safety_store.py);
checkpoints over stores, notes or files (tests/test_data_safety_checkpoint.py); train --overwrite
over a store (tests/test_cli_validation.py); export --out over foreign directories
(tests/test_lerobot_export.py).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import importlib.util
import json
import os
from pathlib import Path
import shutil
import stat
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from safe_jax.commands import main as cli
from safe_jax.evaluation import protocol_config
from safe_jax.method import checkpoint
from safe_jax.method import detectors as D
from safe_jax.rollouts import reading, synthetic, video
from safe_jax.rollouts import store as S
from safe_jax.shared import output_lock

pytestmark = pytest.mark.timeout(60)
HAVE_RERUN = importlib.util.find_spec("rerun") is not None
HAVE_IMAGEIO = importlib.util.find_spec("imageio") is not None
FAST = ["--epochs", "1", "--lrs", "1e-3", "--l2s", "1e-2"]


# ----------------------------------------------------------------------------- helpers


def _tree(root: Path) -> dict[str, str]:
    """relative path -> sha256 of every regular file, its kind for anything else (a FIFO is never opened)."""
    out = {}
    for p in sorted(root.rglob("*")):
        mode = os.lstat(p).st_mode
        if stat.S_ISREG(mode):
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
        else:
            out[str(p.relative_to(root))] = "link" if stat.S_ISLNK(mode) else "dir" if stat.S_ISDIR(mode) else "other"
    return out


def refused(capsys, argv: list[str], root: Path, match: str) -> str:
    """Run ``safe-jax argv``: exit != 0, one ``safe-jax <cmd>: error:`` line holding ``match``, no
    traceback, and the tree under ``root`` unchanged."""
    before = _tree(root)
    rc = cli.entry(argv)
    err = capsys.readouterr().err
    assert rc != 0, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("safe-jax ")]
    assert len(lines) == 1 and lines[0].startswith(f"safe-jax {argv[0]}: error: "), err
    assert match in lines[0], lines[0]
    assert _tree(root) == before
    return lines[0]


def _episode(task=0, ep=0, steps=6, d=4, feature=None):
    rng = np.random.default_rng(task * 100 + ep)
    meta = {"task_id": task, "task_name": f"t{task}", "instruction": "do it", "episode_index": ep,
            "init_state_index": ep, "success": ep % 2 == 0, "seed": 7}
    arrays = {"env_step": np.arange(steps) * 5, "actions": rng.normal(size=(steps, 3, 7)).astype(np.float32),
              "feature/f": rng.normal(size=(steps, d)).astype(np.float32) if feature is None else feature}
    return meta, arrays


def _store(root: Path, n=3) -> Path:
    w = S.RolloutWriter(root)
    for ep in range(n):
        w.write_episode(*_episode(0, ep))
    return root


def _lines(root: Path) -> list[str]:
    return (root / S.MANIFEST).read_text().splitlines()


def _set_lines(root: Path, lines: list[str]) -> None:
    (root / S.MANIFEST).write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def small_store(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn") / "store"
    synthetic.write_store(root, synthetic.SyntheticConfig(episodes_per_task=8, dim=4, min_task_len=6, max_task_len=8))
    return root


@pytest.fixture(scope="module")
def trained(small_store, tmp_path_factory):
    """A detector trained on the synthetic store (records its task split, as online needs)."""
    out = tmp_path_factory.mktemp("trained") / "det"
    assert cli.entry(["train", "--store", str(small_store), "--out", str(out), *FAST]) == 0
    return out


@pytest.fixture(scope="module")
def detector_of(tmp_path_factory):
    """A calibrated detector for the synthetic feature, copied fresh into each test that needs one."""
    cfg = D.DetectorConfig(kind="mlp", input_dim=4, hidden=4)
    _, params = D.split_params(cfg, 0)
    alphas = np.asarray(protocol_config.DEFAULT_ALPHAS)
    bands = np.ones((alphas.size, 8), np.float32)

    def make(path: Path) -> Path:
        return checkpoint.save_detector(path, cfg, params, feature_name=synthetic.FEATURE_NAME, alphas=alphas,
                                        bands=bands, alpha=0.15)
    return make


# ----------------------------------------------------------------------------- writes into foreign targets


@pytest.mark.parametrize("what", ["detector", "notes"])
def test_merge_refuses_a_destination_that_is_not_a_store(tmp_path, capsys, detector_of, what):
    src = _store(tmp_path / "src")
    dest = tmp_path / "dest"
    if what == "detector":
        detector_of(dest)
    else:
        dest.mkdir()
        (dest / "notes.txt").write_text("mine")
    refused(capsys, ["merge", str(src), "--out", str(dest)], tmp_path, "is not a rollout store")


def test_merge_refuses_a_destination_that_is_a_file(tmp_path, capsys):
    src = _store(tmp_path / "src")
    (tmp_path / "dest").write_text("a file")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "is not a directory")


def test_merge_of_a_missing_feature_leaves_no_destination(tmp_path, capsys):
    src = _store(tmp_path / "src")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest"), "--features", "nosuch"], tmp_path,
            "has no ['feature/nosuch']")


def test_the_library_writer_refuses_a_foreign_directory(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    with pytest.raises(S.StoreError, match="is not a rollout store"):
        S.RolloutWriter(tmp_path / "notes")
    assert sorted(p.name for p in (tmp_path / "notes").iterdir()) == ["a.txt"]


@pytest.mark.parametrize("command", ["evaluate", "online", "baselines", "demo"])
@pytest.mark.parametrize("what", ["store", "detector", "file"])
def test_reports_are_not_written_into_a_store_a_detector_or_a_file(tmp_path, capsys, small_store, detector_of,
                                                                   command, what):
    det = detector_of(tmp_path / "det")
    out = {"store": _store(tmp_path / "other_store"), "detector": detector_of(tmp_path / "det2"),
           "file": tmp_path / "file.txt"}[what]
    if what == "file":
        out.write_text("x")
    argv = {"evaluate": ["evaluate", "--store", str(small_store), "--detector", str(det), "--out", str(out)],
            "online": ["online", "--detector", str(det), "--store", str(small_store), "--out", str(out)],
            "baselines": ["baselines", "--store", str(small_store), "--out", str(out)],
            "demo": ["demo", "--out", str(out)]}[command]
    refused(capsys, argv, tmp_path, {"store": "is a rollout store", "detector": "is a detector checkpoint",
                                     "file": "is not a directory"}[what])


@pytest.mark.skipif(not HAVE_RERUN, reason="view needs the rerun extra")
def test_view_refuses_a_save_path_that_is_a_directory(tmp_path, capsys, small_store, detector_of):
    det = detector_of(tmp_path / "det")
    (tmp_path / "x.rrd").mkdir()
    refused(capsys, ["view", str(small_store), "--save", str(tmp_path / "x.rrd"), "--detector", str(det)], tmp_path,
            "is a directory")


# ----------------------------------------------------------------------------- symlinked detectors


def test_calibrate_through_a_symlink_replaces_the_target_and_keeps_the_link(tmp_path, small_store, detector_of):
    real = detector_of(tmp_path / "real")
    link = tmp_path / "latest"
    link.symlink_to(real, target_is_directory=True)
    assert cli.entry(["calibrate", "--detector", str(link), "--store", str(small_store), "--all-successes"]) == 0
    assert link.is_symlink() and link.resolve() == real
    assert checkpoint.load_detector(real).meta["calibration"]["all_successes"] is True


def test_train_overwrite_onto_a_symlink_replaces_the_target_and_keeps_the_link(tmp_path, small_store, detector_of):
    real = detector_of(tmp_path / "real")
    link = tmp_path / "latest"
    link.symlink_to(real, target_is_directory=True)
    assert cli.entry(["train", "--store", str(small_store), "--out", str(link), *FAST, "--overwrite"]) == 0
    assert link.is_symlink() and link.resolve() == real
    assert "train_seconds" in checkpoint.load_detector(real).meta
    assert not list(tmp_path.glob(".*safe-jax*"))  # no lock, no swap leftovers


def test_a_dangling_symlink_is_not_written_through(tmp_path, capsys, small_store):
    (tmp_path / "latest").symlink_to(tmp_path / "nowhere")
    refused(capsys, ["train", "--store", str(small_store), "--out", str(tmp_path / "latest"), *FAST], tmp_path,
            "not a safe-jax detector")


# ----------------------------------------------------------------------------- one writer per output


def test_a_second_writer_is_refused_while_the_first_lives(tmp_path, capsys, small_store):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        output_lock.lock_path(tmp_path / "det").write_text(f"{holder.pid}\n")
        refused(capsys, ["train", "--store", str(small_store), "--out", str(tmp_path / "det"), *FAST], tmp_path,
                f"being written by another safe-jax process (pid {holder.pid}")
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_of_a_killed_writer_is_taken_over(tmp_path, small_store):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock = output_lock.lock_path(tmp_path / "dest")
    lock.write_text(f"{dead.pid}\n")
    assert cli.entry(["merge", str(small_store), "--out", str(tmp_path / "dest")]) == 0
    assert not lock.exists() and len(S.read_manifest(tmp_path / "dest")) == len(S.read_manifest(small_store))


# ----------------------------------------------------------------------------- files that would block or never end


@pytest.mark.timeout(20)
def test_a_fifo_manifest_is_refused_without_blocking(tmp_path, capsys):
    src = _store(tmp_path / "src")
    (src / S.MANIFEST).unlink()
    os.mkfifo(src / S.MANIFEST)
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "is a FIFO, not a regular file")


@pytest.mark.timeout(20)
def test_a_fifo_named_like_an_episode_is_refused_without_blocking(tmp_path, capsys):
    src = _store(tmp_path / "src")
    os.mkfifo(src / "episodes" / "task000_ep0009.npz")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "is a FIFO")


@pytest.mark.timeout(20)
def test_a_manifest_linked_to_dev_zero_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    (src / S.MANIFEST).unlink()
    (src / S.MANIFEST).symlink_to("/dev/zero")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "outside the store")


def test_a_manifest_that_is_a_directory_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    (src / S.MANIFEST).unlink()
    (src / S.MANIFEST).mkdir()
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "is a directory")


def test_a_manifest_over_the_size_cap_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(reading, "MAX_MANIFEST_BYTES", 100)
    src = _store(tmp_path / "src")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "over the 100-byte cap")


def test_a_manifest_line_over_the_line_cap_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    _set_lines(src, [*_lines(src), " " * (reading.MAX_MANIFEST_LINE_BYTES + 1) + "{}"])
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "bytes long (at most")


# ----------------------------------------------------------------------------- manifest lines


def test_json_nested_200000_deep_is_refused_without_recursion(tmp_path, capsys):
    src = _store(tmp_path / "src")
    _set_lines(src, [*_lines(src), "[" * 200_000 + "]" * 200_000])
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path,
            f"JSON nested 200000 levels deep (at most {reading.MAX_JSON_DEPTH})")


def test_a_non_utf8_manifest_line_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    (src / S.MANIFEST).write_bytes((src / S.MANIFEST).read_bytes() + b'{"key": "\xff\xfe"}\n')
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "line 4 is not UTF-8 text")


@pytest.mark.parametrize("field", ["success", "task_id"])
def test_a_second_line_that_contradicts_the_first_is_refused_naming_both(tmp_path, capsys, field):
    src = _store(tmp_path / "src")
    rec = json.loads(_lines(src)[0])
    flipped = {**rec, field: (not rec["success"]) if field == "success" else 5}
    _set_lines(src, [*_lines(src), json.dumps(flipped)])
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path,
            "lines 1 and 4 disagree about episode task000_ep0000")


def test_a_rewritten_episode_supersedes_its_earlier_line(tmp_path):
    """A re-collected episode (e.g. --retry-errors) appends a new line that its new file agrees with."""
    src = _store(tmp_path / "src")
    meta, arrays = _episode(0, 0)
    S.RolloutWriter(src).write_episode({**meta, "success": not meta["success"]}, arrays)
    assert S.read_manifest(src)[0]["success"] is (not meta["success"])


def test_a_single_line_that_contradicts_its_file_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    lines = _lines(src)
    rec = json.loads(lines[0])
    _set_lines(src, [json.dumps({**rec, "success": not rec["success"]}), *lines[1:]])
    refused(capsys, ["train", "--store", str(src), "--out", str(tmp_path / "det"), *FAST], tmp_path,
            "contradicts its manifest line")


@pytest.mark.parametrize("value, match", [(2**40, "'task_id' 1099511627776 is out of range"),
                                          (10**30, "is out of range"),
                                          (1e30, "'task_id' must be an integer, got 1e+30")])
def test_a_task_id_the_arrays_cannot_hold_is_refused(tmp_path, capsys, value, match):
    src = _store(tmp_path / "src")
    lines = _lines(src)
    _set_lines(src, [json.dumps({**json.loads(lines[0]), "task_id": value}), *lines[1:]])
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, match)


def test_the_writer_refuses_a_task_id_out_of_range(tmp_path):
    meta, arrays = _episode(0, 0)
    with pytest.raises(S.StoreError, match="out of range"):
        S.RolloutWriter(tmp_path / "s").write_episode({**meta, "task_id": 2**40}, arrays)


# ----------------------------------------------------------------------------- episode files


@pytest.mark.parametrize("feature, match", [
    (np.ones((6, 4), np.complex64), "'feature/f' has dtype complex64; an episode holds only booleans"),
    (np.ones((6, 4), np.int32), "features must be real floats"),
    (np.full((6, 4), "x"), "an episode holds only booleans, integers and real floats"),
], ids=["complex", "unicode", "integer"])
def test_a_feature_that_is_not_real_floats_is_refused(tmp_path, capsys, feature, match):
    src = _store(tmp_path / "src")
    meta, arrays = _episode(0, 7, feature=feature)
    full = {**meta, "schema_version": 1, "key": S.episode_key(0, 7), "num_steps": 6, "features": ["f"]}
    np.savez_compressed(src / "episodes" / "task000_ep0007.npz", **arrays, __meta__=np.array(json.dumps(full)))
    refused(capsys, ["train", "--store", str(src), "--out", str(tmp_path / "det"), *FAST], tmp_path, match)


def test_a_plain_npy_named_npz_is_refused_before_it_is_read(tmp_path, capsys, monkeypatch):
    src = _store(tmp_path / "src")
    read = []
    monkeypatch.setattr(np.lib.format, "read_array", lambda *a, **k: read.append(a) or np.zeros(1))
    np.save(tmp_path / "big.npy", np.zeros((1000, 1000), np.float32))
    (tmp_path / "big.npy").rename(src / "episodes" / "task000_ep0008.npz")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "not an .npz archive")
    assert not read


def test_an_episode_file_over_the_size_cap_is_refused_before_it_is_opened(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(reading, "MAX_EPISODE_BYTES", 100)
    src = _store(tmp_path / "src")
    refused(capsys, ["train", "--store", str(src), "--out", str(tmp_path / "det"), *FAST], tmp_path,
            "over the 100-byte cap")


def test_an_npy_header_declaring_more_than_its_record_is_refused(tmp_path, capsys):
    src = _store(tmp_path / "src")
    path = src / "episodes" / "task000_ep0001.npz"
    meta, arrays = S.read_episode(path)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, value in {**arrays, "__meta__": np.array(json.dumps(meta))}.items():
            with z.open(f"{name}.npy", "w") as fh:
                if name == "feature/f":  # a header claiming 10**9 rows over the 6 rows' bytes
                    np.lib.format.write_array_header_1_0(fh, {"descr": "<f4", "fortran_order": False,
                                                              "shape": (10**9, 4)})
                    fh.write(value.tobytes())
                else:
                    np.lib.format.write_array(fh, value)
    refused(capsys, ["train", "--store", str(src), "--out", str(tmp_path / "det"), *FAST], tmp_path,
            "declares shape (1000000000, 4) of float32")


@pytest.mark.skipif(not HAVE_IMAGEIO, reason="videos need imageio")
def test_a_video_with_more_frames_than_its_episode_is_refused_before_decoding(tmp_path, monkeypatch):
    import imageio.v2 as imageio

    store = _store(tmp_path / "src", n=1)
    (store / "videos").mkdir()
    imageio.mimwrite(store / "videos" / "a.mp4", [np.zeros((32, 32, 3), np.uint8)] * 40, fps=10,
                     macro_block_size=1)
    decoded = []
    real = video._declared
    monkeypatch.setattr(video, "_declared", lambda r: decoded.append(1) or real(r))
    meta = {**S.read_manifest(store)[0], "video": "videos/a.mp4"}
    with pytest.raises(S.StoreError, match="declares 40 frames, more than the 7 its episode can hold"):
        video.episode_frames(store, meta)
    assert decoded  # refused from the header


@pytest.mark.skipif(not HAVE_IMAGEIO, reason="videos need imageio")
def test_a_video_whose_frames_exceed_the_byte_cap_stops_decoding(tmp_path, monkeypatch):
    import imageio.v2 as imageio

    imageio.mimwrite(tmp_path / "a.mp4", [np.zeros((32, 32, 3), np.uint8)] * 20, fps=10, macro_block_size=1)
    monkeypatch.setattr(video, "MAX_VIDEO_BYTES", 10 * 32 * 32 * 3)
    monkeypatch.setattr(video, "_declared", lambda r: (None, None))  # a container that declares nothing
    with pytest.raises(S.StoreError, match="stopped decoding it"):
        video.read_video(tmp_path / "a.mp4")


# ----------------------------------------------------------------------------- baselines --methods


@pytest.mark.parametrize("methods, match", [("", "--methods names no method"),
                                            ("nosuch", "unknown --methods ['nosuch']"),
                                            (" , ", "--methods names no method")])
def test_baselines_methods_must_name_known_keys(tmp_path, capsys, small_store, methods, match):
    line = refused(capsys, ["baselines", "--store", str(small_store), "--out", str(tmp_path / "r"),
                            "--methods", methods], tmp_path, match)
    assert "mahalanobis" in line  # the valid keys are listed


# ----------------------------------------------------------------------------- the file system fails on output


@pytest.fixture
def failing_fs(monkeypatch):
    """``fail(under, code)``: every write below ``under`` (create, mkdir, rename) raises OSError(code)."""
    def fail(under: Path, code: int) -> None:
        under = str(under)

        def below(path) -> bool:
            return isinstance(path, str | os.PathLike) and os.path.abspath(os.fspath(path)).startswith(under)

        def guard(real, *, writes_only=False):
            def wrapped(path, *args, **kwargs):
                flags = args[0] if args else kwargs.get("flags", 0)
                writing = not writes_only or flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT)
                if below(path) and writing:
                    raise OSError(code, os.strerror(code), os.fspath(path))
                return real(path, *args, **kwargs)
            return wrapped

        monkeypatch.setattr(os, "open", guard(os.open, writes_only=True))
        monkeypatch.setattr(os, "mkdir", guard(os.mkdir))
        monkeypatch.setattr(os, "replace", guard(os.replace))
        monkeypatch.setattr(os, "rename", guard(os.rename))
    return fail


@pytest.mark.parametrize("code", [errno.EROFS, errno.ENOSPC], ids=["read-only", "full"])
@pytest.mark.parametrize("command", ["merge", "evaluate", "online", "view"])
def test_a_failing_file_system_is_one_line_naming_the_path(tmp_path, capsys, small_store, trained, failing_fs,
                                                           command, code):
    if command == "view" and not HAVE_RERUN:
        pytest.skip("view needs the rerun extra")
    det = trained
    out = tmp_path / "out"
    argv = {"merge": ["merge", str(small_store), "--out", str(out / "store")],
            "evaluate": ["evaluate", "--store", str(small_store), "--detector", str(det), "--out", str(out / "r")],
            "online": ["online", "--detector", str(det), "--store", str(small_store), "--out", str(out / "r")],
            "view": ["view", str(small_store), "--save", str(out / "v.rrd"), "--detector", str(det)]}[command]
    failing_fs(out, code)
    line = refused(capsys, argv, tmp_path, os.strerror(code))
    assert str(out) in line


# ----------------------------------------------------------------------------- the classes of the last four probes


@pytest.mark.parametrize("line", ["null", "[]", "[1, 2]", "3", '"task000_ep0000"', "true"])
def test_every_manifest_line_that_is_not_an_object_is_refused(tmp_path, capsys, line):
    src = _store(tmp_path / "src")
    with open(src / S.MANIFEST, "a", encoding="utf-8") as f:
        f.write(line + "\n")
    refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "not an object")


@pytest.mark.parametrize("name", ["episodes", S.MANIFEST])
def test_a_path_inside_a_store_that_resolves_outside_it_is_refused(tmp_path, capsys, name):
    src = _store(tmp_path / "src")
    outside = tmp_path / "elsewhere" / name
    outside.parent.mkdir()
    shutil.move(src / name, outside)
    (src / name).symlink_to(outside, target_is_directory=outside.is_dir())
    line = refused(capsys, ["merge", str(src), "--out", str(tmp_path / "dest")], tmp_path, "outside the store")
    assert "put the files themselves in the store" in line
    with pytest.raises(S.StoreError, match="outside the store"):
        S.read_manifest(src)


@pytest.fixture
def full_disk(tmp_path):
    """A real file system with no space left: a small tmpfs filled by a file of the test's (skipped where this
    process may not mount one)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mount.stderr.decode().strip()}")
    try:
        with open(mnt / "filler", "wb", buffering=0) as f, contextlib.suppress(OSError):
            while True:
                f.write(b"\0" * 4096)
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.parametrize("command", ["merge", "evaluate", "online", "view", "train", "export"])
def test_every_command_that_writes_onto_a_full_disk_is_one_line_and_leaves_it_unchanged(
        capsys, small_store, trained, full_disk, command):
    if command == "view" and not HAVE_RERUN:
        pytest.skip("view needs the rerun extra")
    out = full_disk / "out"
    argv = {"merge": ["merge", str(small_store), "--out", str(out)],
            "evaluate": ["evaluate", "--store", str(small_store), "--detector", str(trained), "--out", str(out)],
            "online": ["online", "--detector", str(trained), "--store", str(small_store), "--out", str(out)],
            "view": ["view", str(small_store), "--save", str(full_disk / "v.rrd"), "--detector", str(trained)],
            "train": ["train", "--store", str(small_store), "--out", str(out), *FAST],
            "export": ["export", "--format", "lerobot", str(small_store), str(out)]}[command]
    refused(capsys, argv, full_disk, os.strerror(errno.ENOSPC))
