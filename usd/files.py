"""Writing outputs safely: a temporary name beside the target, renamed into place on success.

Every dwg writer goes through :func:`atomic_output` (a file) or :func:`atomic_output_dir` (a
folder), so no half-written output is ever left, no output replaces an input, nothing but a
regular file (or an empty folder, for folder outputs) is replaced, and the result gets the
ordinary umask-derived mode (``mkstemp``/``mkdtemp`` create 0600/0700).
"""
from __future__ import annotations

import contextlib
import errno
import os
import shutil
import stat
import tempfile
from typing import Callable, Iterable, Iterator

from dwg.usd.errors import DwgError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _same_file(a: str, b: str) -> bool:
    if os.path.abspath(a) == os.path.abspath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # either does not exist (yet)
        return False


# Write failures that are the machine's state, not a bug: reported as one line, the temporary removed.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO, errno.EROFS, errno.EACCES, errno.EPERM}


def write_failure(e: OSError, path, field: str = "output path", error: type = DwgError):
    """The one-line error for a write that failed because of the machine (full disk, file too
    large, read-only), or None when ``e`` is something else (then it is a bug and propagates)."""
    if getattr(e, "errno", None) in _WRITE_ERRNOS:
        return error.at(os.fspath(path), field, f"could not be written ({os.strerror(e.errno)})",
                        "free some space or choose another location")
    return None


def _inside(inner: str, folder: str) -> bool:
    a, b = os.path.realpath(inner), os.path.realpath(folder)
    return os.path.commonpath([a, b]) == b


def check_output(path, *, field: str = "output path", inputs: Iterable = (), folder: bool = False,
                 error: type = DwgError, replaceable: Callable[[str], bool] | None = None) -> str:
    """Refuse an output that cannot or must not be written; return the folder it goes into.

    Cheap (no file is created), so callers run it before expensive work. ``inputs``: paths the
    output must not be (by path or ``os.path.samefile``; for a folder output, nor lie inside it).
    ``folder``: the output is a folder, which may exist only if it is empty or ``replaceable(path)``
    says it is one this tool wrote. ``error``: the DwgError subclass to raise.
    """
    path = os.fspath(path)
    if not path:
        raise error.at("''", field, "is empty", "name the output")
    if not folder and path.endswith(tuple(s for s in (os.sep, os.altsep) if s)):
        raise error.at(path, field, "ends in a path separator", "name the file to write")
    for src in inputs:
        if src is None:
            continue
        if _same_file(path, os.fspath(src)):
            raise error.at(path, field, f"is the same file as the input {os.fspath(src)}",
                           "write the output to another path")
        if folder and _inside(os.fspath(src), path):
            raise error.at(path, field, f"the input {os.fspath(src)} lies inside the output folder, which is replaced",
                           "write the output to another folder")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        st = None
    except OSError as e:
        raise error.at(path, field, f"cannot be inspected ({e.strerror})", "choose another path") from None
    if folder:
        if st is not None and not stat.S_ISDIR(st.st_mode):
            raise error.at(path, field, "exists and is not an empty folder (it is a file)", "choose a new folder")
        if st is not None and os.listdir(path) and not (replaceable and replaceable(path)):
            raise error.at(path, field, "exists and is not an empty folder", "choose a new folder")
    elif st is not None and stat.S_ISDIR(st.st_mode):
        raise error.at(path, field, "is a folder", "name the file to write")
    elif st is not None and not stat.S_ISREG(st.st_mode):
        raise error.at(path, field, "exists and is not a regular file", "choose another path")
    out_dir = os.path.dirname(os.path.abspath(path.rstrip(os.sep) or path))
    if not os.path.isdir(out_dir) or not os.access(out_dir, os.W_OK | os.X_OK):
        raise error.at(path, field, f"folder {out_dir} does not exist or is not writable",
                       "choose a writable location")
    return out_dir


@contextlib.contextmanager
def atomic_output(path, *, field: str = "output path", inputs: Iterable = (), suffix: str = "",
                  error: type = DwgError) -> Iterator[str]:
    """Yield a temporary file path beside ``path``; on success it is renamed onto ``path``.

    Checks as :func:`check_output` first. Any exception (KeyboardInterrupt included) removes the
    temporary and propagates. The final file's mode is 0666 less the umask.
    """
    path = os.fspath(path)
    out_dir = check_output(path, field=field, inputs=inputs, error=error)
    try:  # os.access can say yes where creating a file still fails (e.g. /proc, a read-only mount)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=out_dir)
    except OSError as e:
        raise error.at(path, field, f"cannot create a file in {out_dir} ({e.strerror})",
                       "choose a writable location") from None
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        failure = write_failure(e, path, field, error)
        if failure is not None:
            raise failure from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_output_dir(path, *, field: str = "output folder", inputs: Iterable = (),
                      error: type = DwgError, replaceable: Callable[[str], bool] | None = None) -> Iterator[str]:
    """Yield a temporary folder beside ``path``; on success it replaces ``path`` (absent, empty, or
    a folder ``replaceable(path)`` recognises as this tool's own earlier output).

    Any exception removes the temporary folder and what is in it. The final mode is 0777 less the umask.
    """
    path = os.fspath(path).rstrip(os.sep) or os.fspath(path)
    out_dir = check_output(path, field=field, inputs=inputs, folder=True, error=error, replaceable=replaceable)
    try:
        tmp = tempfile.mkdtemp(prefix=".tmp-", dir=out_dir)
    except OSError as e:
        raise error.at(path, field, f"cannot create a folder in {out_dir} ({e.strerror})",
                       "choose a writable location") from None
    old, done = None, False
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if os.path.isdir(path):
            if os.listdir(path):  # replaceable, checked above: moved aside, removed once the new one is in
                old = tempfile.mkdtemp(prefix=".old-", dir=out_dir)
                os.replace(path, os.path.join(old, "previous"))
            else:
                os.rmdir(path)
        os.replace(tmp, path)
        done = True
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        failure = write_failure(e, path, field, error)
        if failure is not None:
            raise failure from None
        raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if old is not None:
            if not done and not os.path.exists(path):  # put the earlier output back
                os.replace(os.path.join(old, "previous"), path)
            shutil.rmtree(old, ignore_errors=True)
