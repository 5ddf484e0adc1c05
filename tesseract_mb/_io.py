"""Files: atomic writes and validated ``.npz`` reads (never unpickling anything)."""

from __future__ import annotations

import os
import stat
import tempfile
import zipfile
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["atomic_write", "check_replaceable", "open_npz", "package_version"]


def package_version() -> str:
    """The installed tesseract-mb version ("0.0.0+unknown" in an uninstalled source tree)."""
    try:
        return version("tesseract-mb")
    except PackageNotFoundError:
        return "0.0.0+unknown"


def check_replaceable(path: str | os.PathLike[str]) -> Path:
    """Refuse an output path that is anything but a new or a regular file.

    The atomic rename of `atomic_write` would replace whatever is there: a symlink (and not
    the file it points to), a FIFO, a device node. Those, and directories, are refused with a
    clear error; so is a missing directory.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise ValueError(f"The directory {str(directory)!r} of the output file does not exist.")
    try:
        mode = os.lstat(target).st_mode
    except FileNotFoundError:
        return target
    if stat.S_ISDIR(mode):
        raise ValueError(f"The output {str(target)!r} is a directory; name a file.")
    if not stat.S_ISREG(mode):
        kind = "a symbolic link" if stat.S_ISLNK(mode) else "not a regular file"
        raise ValueError(
            f"The output {str(target)!r} is {kind}; refusing to replace it (name a new or a "
            "regular file)."
        )
    return target


def atomic_write(path: str | os.PathLike[str], write: Callable[[Any], None]) -> Path:
    """Write a file through ``write(fileobj)`` into a temporary file, then rename it into place.

    Nothing is left half-written: on any error the temporary file is removed and the target
    (if it existed) is untouched. The data are flushed to disk (fsync) before the rename, and
    only a new or regular file is replaced (`check_replaceable`).
    """
    target = check_replaceable(path)
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates the file 0600; give it the permissions a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def open_npz(
    path: str | Path, fmt: str, version: int | tuple[int, ...], what: str
) -> dict[str, NDArray[Any]]:
    """Read every array of a ``.npz`` file and check its format tag and version (or versions)."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"The {what} file {str(p)!r} does not exist.")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{str(p)!r} is not a tesseract-mb {what} file (not an .npz archive).")
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(
            f"{str(p)!r} is not a tesseract-mb {what} file (not a readable .npz): {exc}"
        ) from exc
    except Exception as exc:  # zipfile.BadZipFile and friends
        raise ValueError(f"{str(p)!r} is not a tesseract-mb {what} file: {exc}") from exc
    tag = data.get("format", np.array(""))
    got = str(tag) if tag.shape == () and tag.dtype.kind == "U" else repr(tag)
    if got != fmt:
        raise ValueError(
            f"{str(p)!r} is not a tesseract-mb {what} file (format tag {got!r}, expected {fmt!r})."
        )
    ver = data.get("format_version")
    if ver is None or ver.shape != () or ver.dtype.kind not in "iu" or int(ver) not in versions:
        reads = " or ".join(str(v) for v in versions)
        raise ValueError(
            f"{str(p)!r} has {what} format version {None if ver is None else ver.tolist()!r}; "
            f"this version of tesseract-mb reads version {reads}."
        )
    return data
