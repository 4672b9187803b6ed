"""Safe file output: atomic writes that never overwrite without ``force``.

Every file fluxpilot writes goes to a temporary file in the destination's folder first and is
then renamed over the destination (``os.replace`` is atomic on POSIX and Windows), so an
interrupted run never leaves a half-written file. Arrays are stored as ``.npz`` and read back
with ``allow_pickle=False``; metadata as JSON; never pickle.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from fluxpilot.errors import FluxpilotError, InputFileError

__all__ = ["OutputExistsError", "atomic_path", "check_writable", "load_npz", "read_json",
           "write_bytes", "write_json", "write_npz", "write_text"]


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


class OutputExistsError(FluxpilotError, FileExistsError):
    """An output already exists and ``--force`` was not given."""


def check_writable(path: str | os.PathLike, *, force: bool) -> Path:
    """Raise unless ``path`` may be written: it must not exist (or ``force``) and its folder must."""
    p = Path(path)
    if p.exists() and not force:
        raise OutputExistsError(f"{p}: already exists; pass --force to overwrite it")
    if p.is_dir():
        raise InputFileError(f"{p}: is a directory, expected a file path")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise InputFileError(f"{p}: the folder {parent} does not exist")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, force: bool = False, suffix: str | None = None
                ) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    On any exception the temporary file is removed and ``path`` is untouched.
    """
    p = check_writable(path, force=force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=suffix or p.suffix or ".tmp",
                               dir=p.parent if str(p.parent) else ".")
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs get the usual mode
    try:
        yield tmp_path
        if not force and p.exists():
            raise OutputExistsError(f"{p}: appeared while writing; pass --force to overwrite it")
        os.replace(tmp_path, p)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(path, data: bytes, *, force: bool = False) -> Path:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path, force=force) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str, *, force: bool = False) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return write_bytes(path, text.encode("utf-8"), force=force)


def _jsonable(obj: Any):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path, data: Any, *, force: bool = False) -> Path:
    """Atomically write ``data`` as indented JSON."""
    return write_text(path, json.dumps(data, indent=2, default=_jsonable) + "\n", force=force)


def write_npz(path, *, force: bool = False, **arrays: np.ndarray) -> Path:
    """Atomically write arrays to an uncompressed ``.npz``."""
    with atomic_path(path, force=force, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


def read_json(path) -> Any:
    """Read a JSON file; a missing or malformed file raises :class:`InputFileError`."""
    p = Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputFileError(f"{p}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{p}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}, line {exc.lineno}: invalid JSON ({exc.msg})") from None


def load_npz(path) -> dict[str, np.ndarray]:
    """Read all arrays of an ``.npz`` without pickle."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputFileError(f"{p}: not found") from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputFileError(f"{p}: not a readable .npz array file ({exc})") from None
