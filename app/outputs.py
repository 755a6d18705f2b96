"""The output folder of a run: checked before any work, held by one ``mtled`` at a time, and its result files
published together.

* **Checked first**: ``--out`` must be a folder (or creatable) on a writable file system, and no output name may
  be one of the run's own input files (an image called ``displacement.nii.gz`` in the output folder): a run never
  deletes or overwrites what it reads.
* **Held**: an exclusive ``flock`` on ``DIR/.mtled.lock`` for the whole run. The kernel drops the lock when the
  holder dies, however it dies, so a killed run never leaves the folder stuck; the file itself is removed when the
  run ends.
* **Published together**: the result files are written under temporary names, then renamed into place with
  SIGINT and SIGTERM held back until the last is in place, so an interrupt leaves either all of them or none.
* **Out of space**: a write that fails for want of space removes what it had written and ends the run with an
  :class:`OutputError` (exit 1) naming the file.
"""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import signal
import tempfile
from contextlib import contextmanager

from fuzzy_mtled.preprocessing import InputError

LOCK = ".mtled.lock"
_SPACE = (errno.ENOSPC, errno.EDQUOT)
PUBLISHED: list = []  # result files the current run has put in place (the interrupt message says whether any were)


class OutputError(RuntimeError):
    """An output could not be written (no space left, I/O error): exit 1, nothing half-written left behind."""


def _partial(path: str) -> str:
    """The temporary name of ``path`` in its folder, hidden and keeping the extension (nibabel goes by it)."""
    return os.path.join(os.path.dirname(path), ".partial." + os.path.basename(path))


def no_space(exc: BaseException) -> bool:
    """Whether ``exc`` (an OSError, or h5py's wrapping of one) means the disk or quota is full."""
    return getattr(exc, "errno", None) in _SPACE or "No space left on device" in str(exc) or "Disk quota exceeded" in str(exc)


class OutputFolder:
    """The folder ``path`` a run writes ``names`` into, reading ``inputs`` (paths of the files it reads)."""

    def __init__(self, path: str, names, inputs=()):
        self.path = os.path.abspath(path)
        self.names = tuple(names)
        self.inputs = tuple(os.path.abspath(p) for p in inputs if p)
        self._fd = None
        self._made = []  # folders this run created (removed again if the run leaves them empty)

    def check(self) -> None:
        """Refuse (InputError) a location the run could not write or that holds one of its inputs."""
        p = self.path
        if os.path.exists(p) and not os.path.isdir(p):
            raise InputError(f"--out {p}: exists and is not a folder")
        base = p
        while not os.path.isdir(base):
            if os.path.exists(base):
                raise InputError(f"--out {p}: {base} is not a folder")
            base = os.path.dirname(base)
        try:  # the real test: os.access says yes to root on a read-only file system
            fd, probe = tempfile.mkstemp(prefix=".mtled-probe-", dir=base)
            try:
                os.write(fd, b"0")
            finally:
                os.close(fd)
                os.remove(probe)
        except OSError as exc:
            if no_space(exc):
                raise OutputError(f"--out {p}: no space left on device") from None
            raise InputError(f"--out {p}: cannot write in {base} ({(exc.strerror or str(exc)).lower()})") from None
        for name in self.names:
            for target in (os.path.join(p, name), _partial(os.path.join(p, name))):
                for src in self.inputs:
                    if os.path.exists(target) and os.path.exists(src) and os.path.samefile(target, src):
                        raise InputError(f"--out {p}: the output {name} would replace the input {src}; "
                                         "choose another --out or rename the input")

    def acquire(self) -> None:
        """Create the folder and take its lock; InputError if another run holds it."""
        missing = []
        d = self.path
        while not os.path.isdir(d):
            missing.append(d)
            d = os.path.dirname(d)
        os.makedirs(self.path, exist_ok=True)
        self._made = missing
        fd = os.open(os.path.join(self.path, LOCK), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise InputError(f"--out {self.path}: in use by another mtled run (pid {holder}); wait for it or choose another --out") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._fd = fd
        PUBLISHED.clear()  # this run's results, not an earlier run's in the same process

    def release(self) -> None:
        """Drop the lock (and its file); remove the folders this run created if it left them empty."""
        if self._fd is not None:
            try:
                os.remove(os.path.join(self.path, LOCK))
            except FileNotFoundError:
                pass
            os.close(self._fd)
            self._fd = None
        for d in self._made:  # innermost first
            try:
                os.rmdir(d)
            except OSError:
                break

    @contextmanager
    def claim(self):
        """check(), acquire(), and release() whatever ends the run."""
        self.check()
        self.acquire()
        try:
            yield self
        finally:
            self.release()

    def require(self, nbytes: int) -> None:
        """OutputError unless the folder's file system has ``nbytes`` free: rerun's file sink blocks for good if
        the disk is full while a recording opens, so a run that could not even write its first frames stops here."""
        free = shutil.disk_usage(self.path).free
        if free < nbytes:
            raise OutputError(f"--out {self.path}: no space left on device ({free // 1024} KiB free, the run's first "
                              f"outputs need {nbytes // 1024 + 1} KiB)")

    def file(self, name: str) -> str:
        return os.path.join(self.path, name)

    def clean(self) -> None:
        """Remove a previous run's outputs (only the output names; check() made sure none is an input)."""
        for name in self.names:
            for p in (self.file(name), _partial(self.file(name))):
                if os.path.lexists(p):
                    os.remove(p)

    def publish(self, writers: dict) -> None:
        """Write every result {name: writer(path)} under a temporary name, then rename them all into place with
        SIGINT and SIGTERM held back until the last is in place (:func:`_signals_held`): all appear, or none."""
        written = []
        try:
            for name, write in writers.items():
                tmp = _partial(self.file(name))
                os.makedirs(os.path.dirname(tmp), exist_ok=True)  # a stage's own folder (STAGE_OUTPUTS)
                written.append(tmp)
                write(tmp)
        except BaseException as exc:
            for tmp in written:  # and what the writer staged inside it (results.py writes atomically too)
                for p in [tmp] + [os.path.join(self.path, f) for f in os.listdir(self.path) if os.path.basename(tmp) in f]:
                    if os.path.lexists(p):
                        os.remove(p)
            if isinstance(exc, OSError) and no_space(exc):
                raise OutputError(f"cannot write {self.file(name)}: no space left on device; nothing written") from None
            if isinstance(exc, OSError):
                raise OutputError(f"cannot write {self.file(name)}: {exc}; nothing written") from None
            raise
        with _signals_held():
            for name, tmp in zip(writers, written):
                os.replace(tmp, self.file(name))
                PUBLISHED.append(self.file(name))


@contextmanager
def _signals_held():
    """SIGINT and SIGTERM recorded, not acted on, inside the block; the first one received is then handed to the
    handler it would have met. (A signal mask would not do: the process's other threads, Taichi's and rerun's,
    take a process-directed signal a masked main thread refuses.) Outside the main thread: no holding."""
    got = []
    old = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            old[sig] = signal.signal(sig, lambda signum, frame: got.append(signum))
    except ValueError:  # not the main thread: signal handlers cannot be set
        pass
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if got:
            handler = old.get(got[0])
            if callable(handler):
                handler(got[0], None)
            elif handler != signal.SIG_IGN:
                raise KeyboardInterrupt
