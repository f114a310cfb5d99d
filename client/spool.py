"""A worker's spool: every tell it has not yet seen acknowledged, one file each, on local disk.

A worker writes the tell of an episode here before it sends it and deletes the file only once the server has
acknowledged it, so an episode survives a server that is down, and the worker itself being killed: the next
worker started on the same directory sends what it finds (:meth:`Spool.pending`).

One file per tell, ``{study}.{trial id}.tell``, written atomically: a temporary file in the same directory,
``fsync``, ``rename``, ``fsync`` of the directory. A file holds one line of JSON (the study, the trial id,
the worker, when it was written, the payload's length and CRC-32) and then the tell in the binary MBW1 form
of :mod:`mboa.client.wire`, the trial's secret in its header (the return and the trajectory as
little-endian float64: what is sent later is bit for bit what the episode produced). The directory is
``0700`` and the files ``0600``: a trial's secret is what lets one complete it.

A live process holds an exclusive ``flock`` on every file it wrote or took, so two workers sharing a
directory (``mboa worker --processes K``) never send each other's tells; a killed process's locks go with
it, and its files are then anyone's. A file that cannot be read, or whose tell the server refused, is moved
to ``rejected/`` next to a ``.reason`` file: nothing is deleted that was not acknowledged.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import threading
import time
import uuid
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mboa.client.schema import Trajectory
from mboa.client.wire import WireError, decode_tell, encode_tell

log = logging.getLogger("mboa.worker")

FORMAT = "mboa-spool-1"
SUFFIX = ".tell"
REJECTED = "rejected"
MAX_HEADER_BYTES = 64 * 1024


class SpoolError(ValueError):
    """A spool file that cannot be read as a tell."""


@dataclass(frozen=True)
class SpooledTell:
    """One tell in the spool: what to send (``study``, ``trial_id``, ``secret``, ``ret``, ``trajectory``)
    and where it is (``path``)."""

    path: Path
    study: str
    trial_id: int
    secret: str | None
    ret: float
    trajectory: Trajectory | None
    worker_id: str | None = None
    written_at: float = 0.0


def default_directory(study: str) -> Path:
    """``$XDG_STATE_HOME/mboa/spool/{study}``, or ``~/.local/state/mboa/spool/{study}``."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "mboa" / "spool" / study


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def encode_entry(
    study: str,
    trial_id: int,
    secret: str | None,
    ret: float,
    trajectory: Trajectory | None,
    worker_id: str | None = None,
    written_at: float | None = None,
) -> bytes:
    """The bytes of one spool file."""
    payload = encode_tell(float(ret), trajectory, secret)
    header = {
        "format": FORMAT,
        "study": study,
        "trial": int(trial_id),
        "worker": worker_id,
        "written_at": time.time() if written_at is None else written_at,
        "bytes": len(payload),
        "crc32": zlib.crc32(payload),
    }
    return json.dumps(header, separators=(",", ":")).encode() + b"\n" + payload


def decode_entry(data: bytes, path: Path) -> SpooledTell:
    """The tell in the bytes of a spool file; :class:`SpoolError` when they are not one."""
    end = data.find(b"\n", 0, MAX_HEADER_BYTES)
    if end < 0:
        raise SpoolError(f"{path}: no header line")
    try:
        header = json.loads(data[:end])
    except ValueError as error:
        raise SpoolError(f"{path}: the header is not JSON: {error}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise SpoolError(f"{path}: not a {FORMAT} file")
    payload = data[end + 1 :]
    if len(payload) != header.get("bytes") or zlib.crc32(payload) != header.get("crc32"):
        raise SpoolError(f"{path}: the tell is damaged (its length or CRC-32 does not match the header)")
    try:
        tell = decode_tell(payload)
    except WireError as error:
        raise SpoolError(f"{path}: {error}") from None
    study, trial_id = header.get("study"), header.get("trial")
    if not isinstance(study, str) or not isinstance(trial_id, int) or isinstance(trial_id, bool):
        raise SpoolError(f"{path}: the header lacks the study or the trial")
    trajectory = tell.trajectory
    if trajectory is not None:  # decode_tell keeps bare arrays, which only the binary tell can carry
        trajectory = Trajectory.from_arrays(*trajectory.arrays(), trajectory.terminated)
    return SpooledTell(
        path=path,
        study=study,
        trial_id=trial_id,
        secret=tell.secret,
        ret=tell.return_,
        trajectory=trajectory,
        worker_id=header.get("worker"),
        written_at=float(header.get("written_at") or 0.0),
    )


class Spool:
    """The spool directory of one worker (or of several sharing it); created if missing.

    Parameters
    ----------
    directory
        Where the files are; :func:`default_directory` gives the worker command's default.
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory).expanduser()
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self._held: dict[Path, int] = {}  # the file of every tell this process holds -> its locked fd
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"Spool({str(self.directory)!r})"

    def path(self, study: str, trial_id: int) -> Path:
        return self.directory / f"{study}.{int(trial_id)}{SUFFIX}"

    def put(
        self,
        study: str,
        trial_id: int,
        secret: str | None,
        ret: float,
        trajectory: Trajectory | None,
        worker_id: str | None = None,
    ) -> SpooledTell:
        """Write a tell to disk (on disk when this returns) and hold it until :meth:`done`, :meth:`reject`
        or :meth:`release`."""
        written_at = time.time()
        data = encode_entry(study, trial_id, secret, ret, trajectory, worker_id, written_at)
        final = self.path(study, trial_id)
        temporary = self.directory / f".{final.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)  # the lock goes with the inode through the rename
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
            os.rename(temporary, final)
            _fsync_directory(self.directory)
        except BaseException:
            os.close(fd)
            temporary.unlink(missing_ok=True)
            raise
        self._hold(final, fd)
        return SpooledTell(final, study, int(trial_id), secret, float(ret), trajectory, worker_id, written_at)

    def done(self, tell: SpooledTell) -> None:
        """The server acknowledged the tell: delete its file."""
        try:
            tell.path.unlink(missing_ok=True)
        finally:
            self._close(tell.path)

    def release(self, tell: SpooledTell) -> None:
        """Keep the file for a later run (this process stops without an acknowledgement)."""
        self._close(tell.path)

    def reject(self, tell: SpooledTell | Path, reason: str) -> Path:
        """Move a file the server refused (or that cannot be read) into ``rejected/``, with its reason."""
        path = tell.path if isinstance(tell, SpooledTell) else tell
        rejected = self.directory / REJECTED
        rejected.mkdir(exist_ok=True, mode=0o700)
        target = rejected / path.name
        try:
            (rejected / f"{path.name}.reason").write_text(reason + "\n")
            os.rename(path, target)
            _fsync_directory(self.directory)
        finally:
            self._close(path)
        return target

    def _hold(self, path: Path, fd: int) -> None:
        with self._lock:
            previous = self._held.pop(path, None)
            self._held[path] = fd
        if previous is not None:
            os.close(previous)

    def _close(self, path: Path) -> None:
        with self._lock:
            fd = self._held.pop(path, None)
        if fd is not None:
            os.close(fd)

    def files(self) -> list[Path]:
        """Every tell file in the spool (held by a live process or not)."""
        return sorted(self.directory.glob(f"*{SUFFIX}"))

    def pending(self, study: str | None = None) -> Iterator[SpooledTell]:
        """The tells (of ``study``, or of all) that no live process holds, oldest first, each taken (held)
        by this process as it is yielded; one that cannot be read is moved to ``rejected/``."""
        for path in sorted(self.files(), key=_mtime):
            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                continue  # acknowledged meanwhile
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)  # a live worker holds it
                continue
            try:
                if os.fstat(fd).st_ino != os.stat(path).st_ino:
                    raise FileNotFoundError(path)
                with open(fd, "rb", closefd=False) as file:
                    data = file.read()
                tell = decode_entry(data, path)
            except FileNotFoundError:
                os.close(fd)  # acknowledged and deleted by its owner while we waited for the lock
                continue
            except SpoolError as error:
                log.error(
                    "an unreadable file in the spool: %s; moved to %s", error, self.directory / REJECTED
                )
                self._hold(path, fd)
                self.reject(path, str(error))  # still holding it
                continue
            if study is not None and tell.study != study:
                os.close(fd)
                continue
            self._hold(path, fd)
            yield tell


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return 0.0
