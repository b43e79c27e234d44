"""One writer per output folder: an advisory lock file ``<folder>/.lock``.

Training run folders, evaluation folders, SUMO study folders and ``dqjl reproduce`` folders are
locked while a command writes to them, so a second command on the same folder stops at once with
a clear error instead of computing everything again and writing duplicate rows. The lock is an
``flock`` on the open file: the operating system drops it when the process ends, however it ends
(a SIGKILL leaves no stale lock). The file holds the owner's process id, for the message. Where
``fcntl`` is missing (Windows) folders are not locked.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

try:  # POSIX
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".lock"


class FolderLockedError(ValueError):
    """Another process is writing to the folder."""


_HELD: dict[str, list[Any]] = {}
"""Locks this process holds: lock file path -> ``[open file, count]`` (re-entrant)."""


class FolderLock:
    """An exclusive lock on ``folder`` (created if missing), held until :meth:`release`, the
    end of a ``with`` block, or the garbage collection of this object. Re-entrant within one
    process (a resume holds its run folder's lock and the trainer takes it again)."""

    def __init__(self, folder: str | Path, what: str = "folder") -> None:
        self.folder = Path(folder)
        self.what = what
        self._key: str | None = None

    def acquire(self) -> FolderLock:
        if self._key is not None or fcntl is None:
            return self
        if self.folder.exists() and not self.folder.is_dir():
            raise FolderLockedError(
                f"{self.what} {self.folder} is a file; valid: a folder (new or one this command"
                " wrote)"
            )
        self.folder.mkdir(parents=True, exist_ok=True)
        key = str((self.folder / LOCK_NAME).resolve())
        if key in _HELD:
            _HELD[key][1] += 1
            self._key = key
            return self
        fh = open(key, "a+", encoding="utf-8")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            owner = fh.read().strip() or "?"
            fh.close()
            raise FolderLockedError(
                f"{self.what} {self.folder} is in use by another dqjl process (pid {owner}); "
                "wait for it to finish, or write to another folder"
            ) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        _HELD[key] = [fh, 1]
        self._key = key
        return self

    def release(self) -> None:
        key, self._key = self._key, None
        entry = _HELD.get(key) if key is not None else None
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            del _HELD[key]
            fcntl.flock(entry[0].fileno(), fcntl.LOCK_UN)
            entry[0].close()

    @property
    def held(self) -> bool:
        return self._key is not None

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a lock object dropped without release()
        if getattr(self, "_key", None) is not None:
            self.release()


def lock_folder(folder: str | Path, what: str = "folder") -> FolderLock:
    """Acquire and return a :class:`FolderLock` on ``folder``."""
    return FolderLock(folder, what).acquire()
