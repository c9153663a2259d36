"""Atomic file writes: a crash or Ctrl-C never leaves a half-written file behind."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from os import PathLike
from pathlib import Path
from typing import IO, Any

from stackgrasp.errors import FormatError, MissingFileError


@contextmanager
def atomic_open(path: str | PathLike[str], mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` (``os.replace``).

    On an exception (including KeyboardInterrupt) the temporary file is removed and ``path``
    is left as it was. Parent directories are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # like a plain open(): mkstemp would leave 0600
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text_atomic(path: str | PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8, ``\n`` line ends on every platform)."""
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def write_bytes_atomic(path: str | PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def write_json_atomic(path: str | PathLike[str], obj: Any, indent: int = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def torch_save_atomic(obj: Any, path: str | PathLike[str]) -> None:
    """``torch.save`` to ``path`` atomically."""
    import torch

    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def file_sha256(path: str | PathLike[str], length: int = 16) -> str:
    """The first ``length`` hex digits of the SHA-256 of the file at ``path`` (read in 1 MiB chunks)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length]


def read_json(path: str | PathLike[str], what: str = "a JSON file") -> Any:
    """The parsed contents of ``path``; a missing file raises :class:`MissingFileError`, text that is
    not JSON a :class:`FormatError` naming the file, its line and ``what`` was expected there."""
    p = Path(path)
    if not p.is_file():
        raise MissingFileError(f"{p}: not found ({what})")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as err:
        raise FormatError(p, f"not text ({what} expected): {err}") from None
    except json.JSONDecodeError as err:
        raise FormatError(p, f"not JSON ({what} expected): {err.msg} at column {err.colno}", line=err.lineno) from None
