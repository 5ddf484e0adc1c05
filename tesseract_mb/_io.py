"""Files: atomic writes and validated ``.npz`` reads (never unpickling anything)."""

from __future__ import annotations

import math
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


#: `open_npz` refuses archives whose arrays would take more than this when read ...
MAX_NPZ_BYTES = 16 * 2**30
#: ... and any member whose array is larger than `RATIO_CHECK_BYTES` and inflates more than
#: `MAX_RATIO` times its compressed size (a zip bomb; tesseract-mb's own arrays of floats
#: and small integers compress 1-20x).
RATIO_CHECK_BYTES = 64 * 2**20
MAX_RATIO = 200.0


def _declared_sizes(path: Path) -> list[tuple[str, int, int]] | None:
    """(array name, bytes it would take, compressed bytes) of every .npy member, read from
    the members' headers alone; None for an archive too damaged to say (np.load's own error
    then says more)."""
    sizes = []
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with archive.open(info) as member:
                    major, _ = np.lib.format.read_magic(member)
                    read = (
                        np.lib.format.read_array_header_1_0
                        if major == 1
                        else np.lib.format.read_array_header_2_0
                    )
                    shape, _, dtype = read(member)
                sizes.append(
                    (info.filename[:-4], math.prod(shape) * dtype.itemsize, info.compress_size)
                )
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None
    return sizes


def _check_inflated_sizes(path: Path, what: str) -> None:
    """The sizes the archive's arrays would take, from their .npy headers, before inflating.

    Only each member's header (magic, shape, dtype) is decompressed here; an archive that
    would inflate beyond `MAX_NPZ_BYTES`, or a member far more compressed than any array
    tesseract-mb writes, is refused with the sizes.
    """
    sizes = _declared_sizes(path)
    if sizes is None:
        return
    for name, nbytes, packed in sizes:
        ratio = nbytes / max(packed, 1)
        if nbytes > RATIO_CHECK_BYTES and ratio > MAX_RATIO:
            raise ValueError(
                f"{str(path)!r}: the array {name!r} would inflate to {nbytes / 2**20:.0f} MiB "
                f"from {packed / 2**20:.2f} MiB ({ratio:.0f}x); refusing a {what} file "
                "compressed far beyond what tesseract-mb writes (a zip bomb?)."
            )
    total = sum(nbytes for _, nbytes, _ in sizes)
    if total > MAX_NPZ_BYTES:
        raise ValueError(
            f"{str(path)!r}: its arrays would take {total / 2**30:.1f} GiB when read, more "
            f"than the {MAX_NPZ_BYTES / 2**30:.0f} GiB a {what} file may take."
        )


def open_npz(
    path: str | Path, fmt: str, version: int | tuple[int, ...], what: str
) -> dict[str, NDArray[Any]]:
    """Read every array of a ``.npz`` file and check its format tag and version (or versions)."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"The {what} file {str(p)!r} is a directory; name an .npz file.")
    if not p.is_file():
        raise ValueError(f"The {what} file {str(p)!r} does not exist.")
    if not zipfile.is_zipfile(p):
        raise ValueError(f"{str(p)!r} is not a tesseract-mb {what} file (not an .npz archive).")
    _check_inflated_sizes(p, what)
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
