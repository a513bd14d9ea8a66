"""Safe output files and folders: how every writer in the package (dataset files,
checkpoints, predictions, exports, figures, reports, run and comparison folders) checks a
target and replaces a file. Not in the paper; it keeps a long experiment from losing data
to a full disk, a link or a second process.

A leaf: it knows no folder layout and imports nothing of sidechannel but its errors. What a
command may not write over (its inputs, the files a run or comparison folder owns) is the
output policy's, `sidechannel.outputs.check_output`, checked before any work; here, at
write time, since a path may have changed since:

- A file target may be missing or a regular file. A folder, a device, a pipe (FIFO) or a
  socket is refused, never replaced; so is a path under something that is not a folder
  (`check_file_target`; `check_folder_target` for a folder).
- A symbolic link is never written through: it is refused, naming where it points.
  Files a writer puts in its own folder (a run's summary.json, a comparison's
  report.md) are refused the same way when a link stands there.
- A file is replaced atomically: written into a temporary file beside it, flushed to
  disk (fsync) and renamed into place, so the path holds the old content or the whole
  new one. The new file gets the permissions any new file gets under the umask
  (mkstemp's 0600 is widened to 0o666 & ~umask before the rename).
- A failed write (a full or read-only disk included) removes the temporary file and
  becomes one line naming the path and the OS error (`os_error`). Writers never see a
  failed write: they write into a `RecordingFile`, which keeps the first OS error and
  drops later writes, and the error is reported once the writer is done (or stopped by
  `check()`). HDF5 is not safe against failed writes (on a full disk it raised from
  destructors, then crashed with a segfault) and torch.save turned one into a cryptic
  RuntimeError; through `RecordingFile` both finish normally. `atomic_h5` is the same
  for an HDF5 file; `write_text`, `save_figure` and `replacing` (for writers that need
  a file name) the same for text, figures and exported models; `append_text` appends
  without following a link.
- `folder_lock`: one writer per folder, by an OS-level lock (`flock` on POSIX,
  `msvcrt.locking` on Windows) that the kernel releases when the process dies, however it dies.
  The holder writes its process id into the lock file, so that a second process is
  refused naming it; `folder_locks` holds the locks of several folders at once.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from sidechannel.errors import UserError

LOCK_NAME = ".lock"


def os_error(path: str | Path, err: OSError, action: str = "write") -> UserError:
    """One line naming the path and the OS error, e.g. `cannot write x.h5: No space
    left on device (errno 28)`."""
    reason = os.strerror(err.errno) if err.errno else (str(err).split("\n")[0] or type(err).__name__)
    code = f" (errno {err.errno})" if err.errno else ""
    return UserError(f"cannot {action} {path}: {reason}{code}")


def check_file_target(path: str | Path) -> Path:
    """`path` as an output file at write time: missing (its nearest existing parent must be
    a folder) or a regular file, which gets replaced. A folder, device, pipe, socket or
    symbolic link is refused; a link is named with where it points, and never followed."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        _check_parents(path)
        return path
    except OSError as err:
        if isinstance(err, NotADirectoryError):
            _check_parents(path)  # names the file that stands where a folder should
        raise os_error(path, err) from None
    if stat.S_ISLNK(st.st_mode):
        raise UserError(_link_message(path))
    if stat.S_ISDIR(st.st_mode):
        raise UserError(f"{path} is a folder; give a file path")
    if not stat.S_ISREG(st.st_mode):
        raise UserError(f"{path} exists and is not a regular file (a device, pipe or socket); refusing to replace it")
    return path


def _link_message(path: Path) -> str:
    try:
        target = os.readlink(path)
    except OSError:
        target = "?"
    return f"{path} is a symbolic link to {target}; refusing to write through it: give the file itself, or remove the link"


def _check_parents(path: Path) -> None:
    """The nearest existing folder above `path` must be a folder (`x.h5/out.h5` is refused)."""
    for parent in path.parents:
        try:
            st = os.stat(parent)
        except FileNotFoundError:
            continue
        except OSError as err:
            raise os_error(path, err) from None
        if not stat.S_ISDIR(st.st_mode):
            raise UserError(f"cannot write {path}: {parent} is not a folder")
        return


def check_folder_target(path: str | Path) -> Path:
    """`path` as an output folder: missing (created later; what is above it must be a
    folder) or a folder, a link to one included; anything else (a file, a device, a
    dangling link) is refused."""
    path = Path(path)
    if os.path.islink(path) and not path.exists():
        raise UserError(f"{path} is a symbolic link to {os.readlink(path)}, which does not exist; give a folder path")
    if path.exists() and not path.is_dir():
        raise UserError(f"{path} exists and is not a folder; give a folder path")
    if not path.exists():
        _check_parents(path)
    return path


def check_free_space(folder: str | Path, need: int, path: str | Path) -> None:
    """Refuse up front when the file system of `folder` has less than `need` bytes free."""
    try:
        usage = shutil.disk_usage(folder)
    except OSError:
        return  # no answer (e.g. an unusual file system): the write itself will tell
    free = usage.free
    if usage.total and free < need:  # a pseudo file system (sysfs, procfs) reports total 0
        raise UserError(f"cannot write {path}: it needs up to {need / 1e6:,.1f} MB and {folder} has {free / 1e6:,.1f} MB free")


_STATUS = Path("/proc/self/status")  # where Linux tells a process its umask


def new_file_mode() -> int:
    """The permissions a new file gets here: 0o666 less the process's umask. The umask is
    read where the OS tells it (Linux's /proc/self/status), else set and reset, to a
    strict value meanwhile so that no file another thread makes then is more open."""
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("Umask:"):
                return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o077)
    os.umask(mask)
    return 0o666 & ~mask


def _temp_beside(path: Path) -> Path:
    """A new, empty temporary file in the folder of `path` (created there, so the
    final rename stays on one file system), with a new file's permissions."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise os_error(path, err) from None
    try:
        os.chmod(name, new_file_mode())  # mkstemp's 0600 would become the file's
    except OSError as err:
        os.close(fd)
        Path(name).unlink(missing_ok=True)
        raise os_error(path, err) from None
    os.close(fd)
    return Path(name)


def _replace(tmp: Path, path: Path) -> None:
    """Rename `tmp` over `path`, checked again (a link or folder may have appeared there
    since; a rename replaces a link, never what it names)."""
    check_file_target(path)
    os.replace(tmp, path)


class WriteFailed(Exception):
    """Raised by `RecordingFile.check` to stop a writer at once after a failed write."""


class RecordingFile:
    """A binary file that never fails a write: the first OSError is kept in `error`
    and later writes are dropped (the file will be discarded). Writers that handle a
    failed write badly (HDF5 crashed, torch.save raised a cryptic RuntimeError) then
    finish normally, and `atomic_write` reports the error; `check()` lets a long writer
    stop early."""

    def __init__(self, path: Path):
        self._f = open(path, "r+b")
        self.error: OSError | None = None

    def _guard(self, call, *args, fallback=None):
        if self.error is None:
            try:
                return call(*args)
            except OSError as err:
                self.error = err
        return fallback

    def write(self, data) -> int:
        size = memoryview(data).nbytes
        written = self._guard(self._f.write, data, fallback=size)
        return size if written is None else written

    def flush(self) -> None:
        self._guard(self._f.flush)

    def truncate(self, size: int | None = None) -> int:
        return self._guard(self._f.truncate, size, fallback=size or 0)

    def read(self, size: int = -1) -> bytes:
        return self._f.read(size)

    def readinto(self, buffer) -> int:
        return self._f.readinto(buffer)

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def check(self) -> None:
        if self.error is not None:
            raise WriteFailed

    def close(self) -> None:
        """Flush to the disk (fsync, so a rename after it cannot expose a partial file)."""
        if self._f.closed:
            return
        self._guard(self._f.flush)
        self._guard(os.fsync, self._f.fileno())
        self._f.close()


def atomic_write(path: str | Path, write: Callable[[RecordingFile], None], *, need: int = 0) -> Path:
    """Replace the file `path` by what `write(f)` writes into `f`, a `RecordingFile`
    on a temporary file beside `path`.

    `path` is checked first (`check_file_target`), and so is the free space when
    `need` (an upper bound on the size in bytes) is given. Afterwards `path` holds
    either its old content or the complete new one, never a partial file. A failed
    write anywhere becomes a `UserError` naming `path` and the OS error; on any
    failure the temporary file is removed."""
    path = check_file_target(path)
    if need:
        check_free_space(_existing_parent(path), need, path)
    tmp = _temp_beside(path)
    sink = None
    try:
        sink = RecordingFile(tmp)
        try:
            write(sink)
        except WriteFailed:
            pass
        sink.close()
        if sink.error is not None:
            raise sink.error
        _replace(tmp, path)
    except OSError as err:
        _discard(sink, tmp)
        raise os_error(path, sink.error if sink is not None and sink.error is not None else err) from None
    except Exception:
        _discard(sink, tmp)
        if sink is not None and sink.error is not None:  # the writer choked on the failed write
            raise os_error(path, sink.error) from None
        raise
    except BaseException:
        _discard(sink, tmp)
        raise
    return path


def _discard(sink: RecordingFile | None, tmp: Path) -> None:
    if sink is not None:
        with contextlib.suppress(OSError):
            sink.close()
    tmp.unlink(missing_ok=True)


def atomic_h5(path: str | Path, fill: Callable, *, need: int = 0) -> Path:
    """Write an HDF5 file with `fill(f, check)` through `atomic_write`; `fill` should
    call `check()` after each large write, to stop as soon as a write failed. The
    attribute complete = True is set last."""
    import h5py

    def write(sink: RecordingFile) -> None:
        with h5py.File(sink, "w") as f:
            fill(f, sink.check)
            sink.check()
            f.attrs["complete"] = True  # last: a file without it was cut short

    return atomic_write(path, write, need=need)


def write_text(path: str | Path, text: str) -> Path:
    """Replace the file `path` by `text` (UTF-8) through `atomic_write`."""
    data = text.encode()
    return atomic_write(path, lambda f: f.write(data))


def save_figure(fig, path: str | Path, **savefig) -> Path:
    """Save a matplotlib figure through `atomic_write`, in the format its suffix names
    (png where it names none matplotlib writes); `savefig` are its keyword arguments."""
    fmt = Path(path).suffix.lstrip(".").lower()
    if fmt not in fig.canvas.get_supported_filetypes():
        fmt = "png"
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, **savefig))


def append_text(path: str | Path, text: str) -> None:
    """Append `text` to the file `path`, created if missing. Checked as `atomic_write`
    checks, and opened without following a link (O_NOFOLLOW), so a link put there
    since is refused too."""
    path = check_file_target(path)
    flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags, 0o666)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise UserError(_link_message(path)) from None
        raise os_error(path, err) from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UserError(f"{path} exists and is not a regular file (a device, pipe or socket); refusing to write to it")
        data = text.encode()
        while data:
            data = data[os.write(fd, data) :]
    except OSError as err:
        raise os_error(path, err) from None
    finally:
        os.close(fd)


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """For a writer that needs a file name (an exporter): yields a temporary file beside
    `path` to write, which replaces `path` when the block ends normally (checked again
    first) and is removed when it raises. `path` is checked on entry (`check_file_target`)."""
    path = check_file_target(path)
    tmp = _temp_beside(path)
    try:
        yield tmp
        try:
            _replace(tmp, path)
        except OSError as err:
            raise os_error(path, err) from None
    finally:
        tmp.unlink(missing_ok=True)


def _existing_parent(path: Path) -> Path:
    for parent in path.parents:
        if parent.exists():
            return parent
    return Path(".")


def _try_lock(fd: int) -> bool:
    """Take an exclusive lock on the open file `fd` without waiting; False if held."""
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt

        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextlib.contextmanager
def folder_lock(folder: str | Path, what: str = "run folder") -> Iterator[Path]:
    """Hold the only writer's lock of `folder` (created if missing) for the block.

    A second process (or a second lock in this one) is refused at once with a
    `UserError`; the kernel drops the lock when the holder exits or is killed, so a
    lock file left behind by a dead process is no obstacle. A folder this call
    created and that holds nothing but the lock file afterwards (the run was refused
    before writing) is removed again, with the parents this call created; so is a
    lock file this call created in a folder there before, where the block raised (a
    refused command leaves no file in another command's folder). It is unlinked while
    still held, so that no process can take a lock on a file that is already gone."""
    folder = check_folder_target(folder)
    created = [p for p in (folder, *folder.parents) if not p.exists()]  # innermost first
    lock_path = folder / LOCK_NAME
    new_lock = not os.path.lexists(lock_path)
    held = False
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)  # never a link's target
    except OSError as err:
        raise os_error(lock_path, err, "create") from None
    try:
        if not _try_lock(fd):
            holder = _lock_holder(fd)
            by = f"process {holder}" if holder else "another sidechannel process"
            raise UserError(f"{folder} is in use by {by} (it holds the lock {lock_path}); wait for it to finish or choose another {what}")
        held = True
        _say_holder(fd)
        yield folder
    except BaseException:
        if held and new_lock and not created:
            with contextlib.suppress(OSError):
                lock_path.unlink()
        raise
    finally:
        os.close(fd)  # releases the lock
        if created:
            with contextlib.suppress(OSError):
                if [p.name for p in folder.iterdir()] in ([], [LOCK_NAME]):
                    lock_path.unlink(missing_ok=True)
                    for p in created:  # fails (and stops) at the first folder not empty
                        p.rmdir()


def _say_holder(fd: int) -> None:
    """Write this process's id into the lock file it holds (best effort: the lock, not the
    text, is what excludes a second writer; the text only names the holder)."""
    with contextlib.suppress(OSError, AttributeError):  # AttributeError: no pwrite (Windows)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)


def _lock_holder(fd: int) -> int | None:
    """The process id the holder wrote into the lock file, where it wrote one."""
    try:
        text = os.pread(fd, 32, 0).decode().strip()
    except (OSError, UnicodeDecodeError, AttributeError):  # AttributeError: no pread (Windows)
        return None
    return int(text) if text.isdigit() else None


@contextlib.contextmanager
def folder_locks(folders: Iterable[str | Path], what: str = "folder") -> Iterator[list[Path]]:
    """`folder_lock` on each of `folders` (in order, each once) for the block: a command
    that writes into several folders (a reproduction's problem folders) holds all of them,
    so that no other command writes into one meanwhile."""
    with contextlib.ExitStack() as stack:
        held = []
        for folder in dict.fromkeys(Path(f) for f in folders):
            held.append(stack.enter_context(folder_lock(folder, what)))
        yield held


@contextlib.contextmanager
def waiting_lock(path: str | Path, timeout: float = 120.0) -> Iterator[Path]:
    """Hold an exclusive lock on the file `path` (created if missing) for a short critical
    section shared by several processes, waiting up to `timeout` seconds for it."""
    import time

    path = Path(path)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise os_error(path, err, "create") from None
    try:
        deadline = time.monotonic() + timeout
        while not _try_lock(fd):
            if time.monotonic() > deadline:
                raise UserError(f"{path} stayed locked by another sidechannel process for {timeout:g} s")
            time.sleep(0.05)
        yield path
    finally:
        os.close(fd)


def lock_is_held(folder: str | Path) -> bool:
    """Whether a live process holds `folder_lock` on `folder` (False when there is no lock
    file, or its holder is gone: the kernel dropped the lock when it died)."""
    lock_path = Path(folder) / LOCK_NAME
    try:
        fd = os.open(lock_path, os.O_RDWR)
    except OSError:
        return False
    try:
        return not _try_lock(fd)
    finally:
        os.close(fd)


def locks_folder(arg: str, what: str = "folder", check: Callable[[Path], object] | None = None) -> Callable:
    """Decorator: hold `folder_lock` on the folder passed as argument `arg` for the call;
    `check(folder)` first, so that a folder refused by it gets no lock file either (the
    call checks it again under the lock)."""
    import functools
    import inspect

    def wrap(func: Callable) -> Callable:
        sig = inspect.signature(func)

        @functools.wraps(func)
        def locked(*args, **kwargs):
            folder = sig.bind(*args, **kwargs).arguments[arg]
            if check is not None:
                check(Path(folder))
            with folder_lock(folder, what):
                return func(*args, **kwargs)

        return locked

    return wrap
