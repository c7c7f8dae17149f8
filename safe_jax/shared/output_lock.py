"""One writer per output: a lock file beside the target, so two runs writing the same ``--out``
cannot interleave (one wins, the other is refused in one line).

The lock is ``.<name>.safe-jax-lock`` in the target's parent directory (beside the target, not in
it: the target may not exist yet, and a directory swapped in by rename must not carry it). It is
created with ``O_CREAT | O_EXCL`` and holds the writer's pid; it is removed when the block ends.
A lock whose pid is no longer alive (a killed run) is stale and taken over. Within one process the
lock is re-entrant: a command that holds it may call a library writer that takes it again.
"""

from __future__ import annotations

from collections.abc import Iterator
import contextlib
import os
from pathlib import Path

from safe_jax.shared.errors import OutputBusyError, OutputError

LOCK_SUFFIX = ".safe-jax-lock"
_held: dict[Path, int] = {}  # lock file -> nesting depth, in this process


def lock_path(target: str | os.PathLike) -> Path:
    target = Path(target).absolute()
    return target.parent / f".{target.name}{LOCK_SUFFIX}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _holder(lock: Path) -> int | None:
    """The pid written in ``lock``, or None when it is unreadable (being written, or not ours)."""
    try:
        text = lock.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
    return int(text) if text.isdigit() else None


def live_holder(target: str | os.PathLike) -> int | None:
    """The pid of the live process that holds ``target``'s lock, or None (no lock, or a stale one)."""
    pid = _holder(lock_path(target))
    return pid if pid is not None and _pid_alive(pid) else None


def _create(lock: Path) -> bool:
    try:
        fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, f"{os.getpid()}\n".encode("ascii"))
    except OSError:
        os.close(fd)
        lock.unlink()  # an empty lock (a full disk) would name no process and block every later run
        raise
    os.close(fd)
    return True


@contextlib.contextmanager
def holding(target: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of ``target`` for the block; an :class:`OutputBusyError` if a live process holds it."""
    lock = lock_path(target)
    if lock in _held:
        _held[lock] += 1
        try:
            yield
        finally:
            _held[lock] -= 1
        return
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        created = _create(lock)
        if not created:
            pid = _holder(lock)
            if pid is not None and pid != os.getpid() and _pid_alive(pid):
                raise OutputBusyError(f"{Path(target)} is being written by another safe-jax process (pid {pid}, "
                                      f"lock {lock}); wait for it or choose another output")
            if pid is None:
                raise OutputBusyError(f"{lock} is in the way of writing {Path(target)} and names no process; "
                                      "remove it if no other safe-jax run writes there")
            lock.unlink()  # stale: its process is gone
            created = _create(lock)
            if not created:
                raise OutputBusyError(f"{Path(target)} is being written by another safe-jax process (lock {lock})")
    except OSError as e:
        raise OutputError(lock, e) from e
    _held[lock] = 1
    try:
        yield
    finally:
        del _held[lock]
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
