"""Atomic file writes: a reader, or a process killed at any instant, sees the old file or the
complete new one, never half of one.

The one mechanism every writer of the project uses (episode files, reports, online-calibration
state, Rerun recordings, videos): write a temp file in the target's own directory (so the
rename cannot cross file systems), fsync it, ``os.replace`` it over the target, and on any
failure remove the temp file. Temp names start with ``.<name>.`` and end in ``.tmp`` (or the
caller's suffix), so a reader that lists ``*.npz`` / ``*.json`` never sees one. A failure of the
file system itself (read-only, no space, not a directory) is an
:class:`~safe_jax.shared.errors.OutputError` naming the target, which the dispatcher prints as one line.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
import contextlib
import errno
import io
import os
from pathlib import Path
import tempfile
from typing import Any, BinaryIO

import numpy as np

from safe_jax.shared.errors import OutputError

# mkstemp creates 0600; what we write is data other users of the machine read.
FILE_MODE = 0o644


@contextlib.contextmanager
def replacing(path: str | os.PathLike, *, suffix: str = ".tmp", sync_dir: bool = False) -> Iterator[Path]:
    """A temp path beside ``path`` for a writer that wants a file name (e.g. a library that saves
    to a path); when the block ends without an error the file is fsynced and renamed over ``path``,
    otherwise it is removed (with the directories made for it). ``sync_dir`` also fsyncs the directory,
    so the rename itself survives a power loss (not only a killed process)."""
    path = Path(path)
    if path.is_dir():  # os.replace would say "Is a directory" only after the whole write
        raise OutputError(path, IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR)))
    try:
        with made_dirs(path.parent):
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
            os.close(fd)
            try:
                yield Path(tmp)
                with open(tmp, "rb+") as f:
                    os.fsync(f.fileno())
                os.chmod(tmp, FILE_MODE)
                os.replace(tmp, path)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise
    except OSError as e:
        if isinstance(e, OutputError):
            raise
        raise OutputError(path, e) from e
    if sync_dir:
        fsync_dir(path.parent)


@contextlib.contextmanager
def made_dirs(directory: str | os.PathLike) -> Iterator[Path]:
    """``directory`` created (with its missing parents) for the block; when the block fails, the directories
    this created are removed again if they are still empty, so a failed command leaves the tree as it was."""
    directory = Path(directory)
    missing = []
    d = directory.absolute()
    while not d.exists() and d != d.parent:
        missing.append(d)
        d = d.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        yield directory
    except BaseException:
        for d in missing:  # deepest first; os.rmdir removes only an empty directory
            with contextlib.suppress(OSError):
                os.rmdir(d)
        raise


def fsync_dir(directory: str | os.PathLike) -> None:
    """fsync a directory, so the renames and creations in it survive a power loss."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_bytes(path: str | os.PathLike, write: Callable[[BinaryIO], object], *, sync_dir: bool = False) -> Path:
    """``write(f)`` into a binary file that replaces ``path`` atomically."""
    with replacing(path, sync_dir=sync_dir) as tmp, open(tmp, "wb") as f:
        write(f)
    return Path(path)


def write_text(path: str | os.PathLike, text: str, *, sync_dir: bool = False) -> Path:
    """``text`` (UTF-8) as the new content of ``path``, atomically."""
    return write_bytes(path, lambda f: f.write(text.encode("utf-8")), sync_dir=sync_dir)


def write_npz(path: str | os.PathLike, arrays: Mapping[str, Any], *, compressed: bool = False,
              sync_dir: bool = False) -> Path:
    """``arrays`` as the new ``.npz`` at ``path``, atomically. The archive is built in memory first: numpy
    leaves its zip open when a write into a file fails (a full disk), and that zip's close at garbage
    collection then raises a second error; a write of finished bytes fails with the file system's alone."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return write_bytes(path, lambda f: f.write(buf.getbuffer()), sync_dir=sync_dir)
