"""Safe file output: atomic writes that never overwrite without ``force``.

Every file fluxpilot writes goes to a temporary file in the destination's folder first and is
then renamed over the destination (``os.replace`` is atomic on POSIX and Windows), so an
interrupted run never leaves a half-written file. Arrays are stored as ``.npz`` and read back
with ``allow_pickle=False``; metadata as JSON; never pickle.

Reading is as careful as writing: a file that is truncated, corrupt, of another kind (a
``.npy`` where an ``.npz`` belongs), nested too deeply or larger than the caller allows raises
:class:`~fluxpilot.errors.InputFileError` with one line naming the file, never a traceback.
Every operating-system error on an output (no permission, a read-only or full disk, a name
too long for the file system) is an :class:`~fluxpilot.errors.InputFileError` naming the path.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import signal
import stat
import tempfile
import threading
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from fluxpilot.errors import FluxpilotError, InputFileError, printable, quote

__all__ = ["FolderLockedError", "OutputExistsError", "atomic_path", "check_input_kept",
           "begins_with", "check_writable", "folder_lock", "folder_locked", "load_npz",
           "finite_json", "json_text", "read_json", "refuse_links", "sha256_file",
           "shown_path", "write_bytes", "write_json", "write_npz", "write_text",
           "write_texts"]

MAX_ARRAY_BYTES = 8 * 2**30
"""Largest array (bytes, uncompressed) :func:`load_npz` reads unless told otherwise."""
_TMP_PREFIX_CHARS = 64  # of the destination's name in a temporary file's name


def _tmp_prefix(name: str) -> str:
    """The start of ``name`` a temporary file's name repeats: at most
    :data:`_TMP_PREFIX_CHARS` characters and as many bytes (a name of 4-byte characters,
    itself under 255 bytes, had made a temporary name over the limit)."""
    head = name[:_TMP_PREFIX_CHARS]
    while len(os.fsencode(head)) > _TMP_PREFIX_CHARS:
        head = head[:-1]
    return head


def temporary_of(name: str, targets) -> bool:
    """Whether the file name ``name`` is the temporary file that an atomic write of one of
    the file names ``targets`` (:func:`atomic_path`: ``.NAME.XXXXXXXX.ext``, mkstemp's 8
    random characters), or a writability probe, leaves behind when its process is killed;
    an editor's ``.NAME.swp`` is not.

    Examples
    --------
    >>> temporary_of(".table.csv.1g45bzru.csv", {"table.csv"}), temporary_of(".git", {"a"})
    (True, False)
    >>> temporary_of(".scenario.toml.swp", {"scenario.toml"})
    False
    """
    if re.fullmatch(r"\.fluxpilot-probe\.[a-z0-9_]{8}", name):
        return True
    return any(re.fullmatch(re.escape(f".{_tmp_prefix(t)}.") + r"[a-z0-9_]{8}"
                            + re.escape(Path(t).suffix[:16] or ".tmp"), name)
               for t in targets)


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()


class OutputExistsError(FluxpilotError, FileExistsError):
    """An output already exists and ``--force`` was not given."""


class FolderLockedError(FluxpilotError):
    """Another process holds the folder's lock (:func:`folder_lock`)."""


def os_error(path, exc: OSError, doing: str = "cannot be written") -> InputFileError:
    """An :class:`InputFileError` naming ``path`` and what the operating system said.

    Examples
    --------
    >>> str(os_error("out/a.png", PermissionError(13, "Permission denied")))
    'out/a.png: cannot be written (Permission denied)'
    """
    if exc.errno == errno.ENAMETOOLONG:   # the longest part: a folder above may be the one
        # fsencode: a name's undecodable bytes are surrogates, which encode() refuses
        name = max(Path(path).parts or ("",), key=lambda part: len(os.fsencode(part)))
        if len(os.fsencode(name)) <= _name_max(path):     # short parts, too many of them
            return InputFileError(f"{shown_path(path)}: the path is too long for the file "
                                  f"system ({len(os.fsencode(str(path)))} bytes)")
        return InputFileError(f"{shown_path(path)}: the name is too long for the file "
                              f"system ({len(os.fsencode(name))} bytes; at most "
                              f"{_name_max(path)} per file or folder name)")
    why = exc.strerror or str(exc) or type(exc).__name__
    err = InputFileError(f"{shown_path(path)}: {doing} ({why[:200]})")
    err.path, err.reason = Path(path), f"{doing} ({why[:200]})"   # to name another path
    return err


def shown_path(path) -> str:
    """A path for a message: printable, and a long one cut in the middle (``quote``'s own
    cut ends in a parenthesis that a message's own would close)."""
    text = printable(str(path))
    return text if len(text) <= 120 else f"{text[:60]}...{text[-40:]} ({len(text)} chars)"


def check_input_kept(path, folder, names, *, doing: str) -> None:
    """Refuse ``doing`` (a command with ``--force``) when its input file ``path`` is one of
    the files ``names`` it would replace in ``folder``: a hand-written scenario or sweep kept
    in the output folder under the name of the resolved copy was overwritten by it.

    Raises
    ------
    FluxpilotError
        Naming the file.
    """
    if path is None or not Path(path).is_file():
        return
    for name in names:
        dst = Path(folder) / name
        if dst.is_file() and os.path.samefile(path, dst):
            raise FluxpilotError(f"{shown_path(path)} is this command's input and {doing} would "
                                 f"replace it with its own {name}: copy it out of "
                                 f"{shown_path(folder)} first, or choose another --out")


def _name_max(path) -> int:
    try:
        return os.pathconf(Path(path).parent if str(Path(path).parent) else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def refuse_links(paths, what: str) -> None:
    """Raise :class:`OutputExistsError` where one of ``paths`` is a symbolic link: a folder
    fluxpilot writes, replaces or cleans inside an output folder (a study's ``runs/<name>``,
    a sweep's ``cells``) must be its own, or ``--force`` would clear, and a rerun replace,
    files of the link's target elsewhere (another project's run had lost its tables).
    ``what`` says what the path is for."""
    for p in map(Path, paths):
        if p.is_symlink():
            raise OutputExistsError(f"{p}: is a link (to {os.readlink(p)}), and fluxpilot "
                                    f"writes {what} there, replacing and removing files: "
                                    "remove the link, or give another --out")


def refuse_unexpanded_home(path: str | os.PathLike) -> None:
    """Refuse (:class:`InputFileError`) an output path whose first part is ``~`` or a
    ``~user`` the shell would expand, where no such file or folder exists here: the shell
    expands it only unquoted, and a quoted ``'~/runs/a'`` had made a folder named ``~`` in
    the current one. A name such as ``~draft.csv`` (no such user) is a name."""
    parts = Path(path).parts
    if not parts or not parts[0].startswith("~") or os.path.lexists(parts[0]):
        return
    home = os.path.expanduser(parts[0])
    if home != parts[0]:
        raise InputFileError(f"{shown_path(path)}: begins with {parts[0]!r}, which only the "
                             f"shell expands, and only unquoted; fluxpilot would create "
                             f"{parts[0]!r} here: write the home folder's path out "
                             f"({home}/...), or leave the quotes off")


_NODE_KINDS = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _special_node(p: Path) -> str | None:
    """What ``p`` is where it is (or links to) a FIFO, a device or a socket; else None."""
    try:
        mode = os.lstat(p).st_mode
        link = stat.S_ISLNK(mode)
        if link:
            mode = os.stat(p).st_mode
    except OSError:                     # gone, or a dangling link: nothing special there
        return None
    for test, kind in _NODE_KINDS:
        if test(mode):
            return f"a link to {kind}" if link else kind
    return None


def check_writable(path: str | os.PathLike, *, force: bool) -> Path:
    """Raise unless ``path`` may be written: it must not exist (or ``force``), its folder must
    exist and accept a new file (checked by creating and removing a temporary one).

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``force`` is false.
    InputFileError
        ``path`` is a folder, a FIFO, a device or a socket (or a link to one), begins with an
        unexpanded ``~``, its folder is missing, not writable, or the name is too long.
    """
    refuse_unexpanded_home(path)
    p = Path(path)
    if isinstance(path, str) and path.endswith(("/", os.sep)) and not p.is_dir():
        # pathlib drops the slash: "plans/" would have become a file named plans
        raise InputFileError(f"{shown_path(path)}: ends in '/', which names a folder, and this "
                             "writes a file: give the file's name")
    try:
        # lexists: a dangling symbolic link is an existing name, replaced only with force
        exists, is_dir = os.path.lexists(p), p.is_dir()
        parent = p.parent if str(p.parent) else Path(".")
        parent_ok = parent.is_dir()
    except OSError as exc:
        raise os_error(p, exc) from None
    if is_dir:  # before "exists": --force would not help, so say what would
        raise InputFileError(f"{p}: is a directory, expected a file path")
    special = _special_node(p) if exists else None
    if special is not None:
        # the write puts a new file in place: --force had replaced a FIFO, or as root
        # /dev/null itself, with a regular file
        raise InputFileError(f"{p}: is {special}, not a regular file, and an output is written "
                             "as a new file put in its place: give a file's name (where the "
                             "command takes --out -, that writes to standard output)")
    if exists and not force:
        raise OutputExistsError(f"{p}: already exists; pass --force to overwrite it")
    if not parent_ok:
        # a file where a folder of the path goes is not a folder that is missing
        blocking = next((a for a in [parent, *parent.parents] if a.exists() and not a.is_dir()),
                        None)
        if blocking is not None:
            raise InputFileError(f"{p}: {blocking} is a file, not a folder")
        raise InputFileError(f"{p}: the folder {parent} does not exist")
    if len(os.fsencode(p.name)) > _name_max(p):
        raise os_error(p, OSError(errno.ENAMETOOLONG, os.strerror(errno.ENAMETOOLONG)))
    try:  # the folder must take a new file (permissions, read-only file systems)
        with _signals_held():        # a Ctrl-C between the two had left the probe behind
            fd, probe = tempfile.mkstemp(prefix=".fluxpilot-probe.", dir=parent)
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise os_error(p, exc) from None
    return p


_HELD = [0]
"""Blocks of :func:`_signals_held` the main thread is in (a list: changed in place)."""
_DEFERRED: list[int] = []
"""Signals a handler deferred (:func:`defer_signal`) until the block is over."""


def signals_held_now() -> bool:
    """Whether the main thread is in :func:`_signals_held`: a signal handler marked
    ``defers_held`` (the command line's) then defers its signal (:func:`defer_signal`)."""
    return _HELD[0] > 0


def defer_signal(signum: int) -> None:
    """Raise ``signum`` again as soon as the :func:`_signals_held` block is over."""
    _DEFERRED.append(int(signum))


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM held back for a few system calls (delivered at the end): an
    interrupt between making a temporary file and the ``try`` that removes it would leave
    the file in the user's folder.

    This thread's mask holds them back from it; but the kernel hands a process's signal to
    any thread that does not mask it (OpenBLAS's workers), and Python then runs the handler
    in the main thread at once. So on the main thread the block is also counted
    (:func:`signals_held_now`): a handler that defers by itself (``defers_held``, the
    command line's) records the signal with :func:`defer_signal`, and any other (Python's
    ``default_int_handler``) is replaced by a recorder for the block (a nested block keeps
    it). What was recorded is raised again as the outermost block ends, each signal once,
    after the handlers and the mask are back as they were (each put back even if a signal
    raises meanwhile: a second Ctrl-C as one was put back had left SIGTERM swallowed and
    both masked).
    """
    main = threading.current_thread() is threading.main_thread()
    held = {signal.SIGINT, signal.SIGTERM}
    masks = hasattr(signal, "pthread_sigmask")
    # before the try: a handler raising here has changed nothing yet (one raising while the
    # mask was set, before the old mask was known, had left the thread masked for good)
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, ()) if masks else None
    level = _HELD[0]
    got: list[int] = []

    def record(signum, frame):
        got.append(signum)
    record.defers_held = True          # a nested block leaves it in place
    previous: list[tuple[int, Any]] = []
    try:
        if masks:
            signal.pthread_sigmask(signal.SIG_BLOCK, held)
        if main:
            _HELD[0] = level + 1
            for s in (signal.SIGINT, signal.SIGTERM):
                h = signal.getsignal(s)
                # one installed from C (None) cannot be put back; an ignored one stays so
                if h is not None and h is not signal.SIG_IGN and not getattr(h, "defers_held",
                                                                              False):
                    previous.append((s, h))
                    signal.signal(s, record)
        yield
    finally:
        if main:
            _HELD[0] = level
        try:
            _put_back(previous)
        finally:
            if main and not level:          # the outermost block: what it held, once each
                pending = list(dict.fromkeys(got + _DEFERRED))
                _DEFERRED.clear()
            else:
                pending = []
                _DEFERRED.extend(got)
            try:
                if masks:
                    signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            finally:
                _each(signal.raise_signal, pending)


def _each(call, items: list) -> None:
    """``call(item)`` for every item, all of them even if one raises (a signal handler run
    by it: the first exception propagates once all are done)."""
    if items:
        try:
            call(items[0])
        finally:
            _each(call, items[1:])


def _put_back(handlers: list) -> None:
    """Install each ``(signal, handler)`` of ``handlers``, all of them even if one of them
    raises as soon as it is installed (a signal that was waiting)."""
    _each(lambda item: signal.signal(*item), handlers)


def _place_new(tmp: Path, p: Path) -> None:
    """Give ``tmp``'s file the name ``p`` only if no file has it, in one step: a hard link
    fails where the name exists, so of two writers of one new file one is refused (a check
    followed by a rename let both succeed, the second's file silently replacing the
    first's). Where the file system has no hard links, the check and the rename."""
    try:
        os.link(tmp, p)
        return
    except FileExistsError:
        raise OutputExistsError(f"{p}: appeared while writing; pass --force to overwrite it") \
            from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK,
                             errno.ENOSYS, errno.EACCES):
            raise
    if os.path.lexists(p):
        raise OutputExistsError(f"{p}: appeared while writing; pass --force to overwrite it")
    os.replace(tmp, p)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, force: bool = False, suffix: str | None = None
                ) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success rename it to ``path``.

    On any exception the temporary file is removed and ``path`` is untouched. An
    operating-system error while writing (no permission, disk full) becomes an
    :class:`~fluxpilot.errors.InputFileError` naming ``path``.
    """
    p = check_writable(path, force=force)
    parent = p.parent if str(p.parent) else Path(".")
    tmp_path = None
    try:
        with _signals_held():     # the file is made and known to the finally below at once
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{_tmp_prefix(p.name)}.",
                                           suffix=suffix or p.suffix[:16] or ".tmp", dir=parent)
                os.close(fd)
            except OSError as exc:
                raise os_error(p, exc) from None
            tmp_path = Path(tmp)
        # mkstemp makes 0600; outputs get the usual mode, and a file replaced (--force) keeps
        # its own (a private one had become world-readable)
        mode = 0o666 & ~_UMASK
        with contextlib.suppress(OSError):
            if force and p.is_file():
                mode = stat.S_IMODE(p.stat().st_mode)
        os.chmod(tmp_path, mode)
        yield tmp_path
        if force:
            os.replace(tmp_path, p)
        else:
            _place_new(tmp_path, p)
    except OSError as exc:
        if isinstance(exc, FluxpilotError):
            raise
        raise os_error(p, exc) from None
    finally:
        if tmp_path is not None:
            with contextlib.suppress(OSError):
                tmp_path.unlink()


def sha256_file(path) -> str:
    """Hex SHA-256 of a file's bytes.

    Raises
    ------
    InputFileError
        The file cannot be read.
    """
    h = hashlib.sha256()
    if os.path.exists(path) and not os.path.isfile(path):
        # a link to /dev/zero in a handed-over folder had been hashed forever
        raise InputFileError(f"{path}: is not a regular file")
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise InputFileError(f"{path}: not found") from None
    except OSError as exc:
        raise os_error(path, exc, "cannot be read") from None
    return h.hexdigest()


LOCK_PATIENCE_S = 0.5
"""How long :func:`folder_lock` retries a lock held by another process before refusing."""


@contextlib.contextmanager
def folder_lock(path: str | os.PathLike) -> Iterator[Path]:
    """Hold an exclusive lock on the folder ``path`` (created if missing) while inside.

    A second process that asks for the same folder's lock gets :class:`FolderLockedError`
    (after retrying for :data:`LOCK_PATIENCE_S`, far longer than the instant a reader's
    :func:`folder_locked` probe holds a shared lock), so two runs can never write their
    files into one folder. The lock is the operating system's (``flock`` on the folder
    itself): it leaves no file behind and dies with its process, even one killed by SIGKILL.
    Where ``fcntl`` is missing (Windows) the folder is not locked.
    """
    refuse_unexpanded_home(path)
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputFileError(f"{p}: exists and is not a folder") from None
    except OSError as exc:
        raise os_error(p, exc, "cannot create the folder") from None
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield p
        return
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError as exc:
        raise os_error(p, exc, "cannot be opened") from None
    try:
        deadline = time.monotonic() + LOCK_PATIENCE_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                # a reader's probe holds a shared lock for an instant; a writer for its run
                if time.monotonic() >= deadline:
                    raise FolderLockedError(f"{p}: another fluxpilot process is writing this "
                                            "folder; wait for it to finish or choose another "
                                            "folder") from None
                time.sleep(0.01)
        yield p
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def begins_with(path: str | os.PathLike, header: bytes) -> bool:
    """Whether the file ``path`` begins with ``header``, after a UTF-8 byte-order mark if
    it has one (as some Windows editors write; the TOML reader skips it too): how a file
    fluxpilot wrote, under its first line, is told from a user's of the same name.

    Raises
    ------
    OSError
        The file cannot be read (``FileNotFoundError`` where it is missing).
    """
    with open(path, "rb") as fh:
        return fh.read(len(header) + 3).removeprefix(b"\xef\xbb\xbf")[:len(header)] == header


def folder_locked(path: str | os.PathLike) -> bool:
    """Whether another process holds :func:`folder_lock` on the folder ``path`` now (False
    where the folder cannot be opened or ``fcntl`` is missing). The probe takes a shared
    lock for an instant and lets it go."""
    try:
        import fcntl
        fd = os.open(path, os.O_RDONLY)
    except (ImportError, OSError):
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def write_bytes(path, data: bytes, *, force: bool = False) -> Path:
    """Atomically write ``data`` to ``path``."""
    with atomic_path(path, force=force) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path, text: str, *, force: bool = False) -> Path:
    """Atomically write UTF-8 ``text`` to ``path``."""
    return write_bytes(path, text.encode("utf-8"), force=force)


def finite_json(obj: Any) -> Any:
    """``obj`` with every float that is not finite as None, numpy values as plain numbers
    and lists, paths as text and keys as text: what strict JSON (RFC 8259) holds, which has
    no NaN or Infinity (Python's json writes them, and strict parsers, JavaScript's and
    jq's, refuse the file). Other objects are left for the encoder.

    Examples
    --------
    >>> finite_json({"a": float("nan"), 1: [np.float64(2.5), np.inf], "p": Path("x")})
    {'a': None, '1': [2.5, None], 'p': 'x'}
    """
    if isinstance(obj, float):            # np.float64 too, a float subclass
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {finite_json(k if isinstance(k, str) else str(k)): finite_json(v)
                for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    if isinstance(obj, np.generic):
        return finite_json(obj.item())
    if isinstance(obj, Path):
        obj = str(obj)
    if isinstance(obj, str) and not obj.isascii():
        return _unicode_text(obj)
    return obj


def _unicode_text(text: str) -> str:
    """``text`` without lone surrogates, which RFC 8259 leaves undefined (serde_json refuses
    them): a file name's undecodable byte, which Python reads as ``\\udcff``, as ``\\xff``.

    Examples
    --------
    >>> _unicode_text("bad\\udcff.csv"), _unicode_text("Å.csv")
    ('bad\\\\xff.csv', 'Å.csv')
    """
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        pass
    try:
        return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
    except UnicodeEncodeError:       # a surrogate no file name's bytes give
        return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _unserialisable(obj: Any):
    """The encoder's fallback: what :func:`finite_json` left is no JSON value (it has turned
    arrays, numpy scalars and paths into ones already)."""
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def json_text(data: Any) -> str:
    """``data`` as indented strict JSON (:func:`finite_json`: a value that is not finite is
    ``null``), with a final newline."""
    return json.dumps(finite_json(data), indent=2, default=_unserialisable,
                      allow_nan=False) + "\n"


def write_json(path, data: Any, *, force: bool = False) -> Path:
    """Atomically write ``data`` as indented strict JSON (:func:`json_text`)."""
    return write_text(path, json_text(data), force=force)


def write_texts(texts: dict, *, force: bool = False) -> None:
    """Atomically write UTF-8 texts ``{path: text}`` that belong together: every one is
    written before any is put in place, so a full disk or a size limit leaves all the old
    files (a sweep's ``results.csv`` new beside its ``results.json`` old had described two
    sweeps without a word)."""
    with contextlib.ExitStack() as stack:
        tmps = [(stack.enter_context(atomic_path(p, force=force)), t) for p, t in texts.items()]
        for tmp, text in tmps:
            tmp.write_bytes(text.encode("utf-8"))


def write_npz(path, *, force: bool = False, **arrays: np.ndarray) -> Path:
    """Atomically write arrays to an uncompressed ``.npz``."""
    with atomic_path(path, force=force, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    return Path(path)


def read_at_most(fh, cap: int) -> bytes | None:
    """The bytes of the open binary file ``fh``, or None where it holds more than ``cap``:
    the cap every reader of a user's file keeps (``/dev/zero`` or a sparse file had been
    read until the memory ran out). A regular file its size shows to be larger is not read;
    a device or a pipe is read up to the cap."""
    try:
        known = os.fstat(fh.fileno()).st_size
    except (AttributeError, OSError, ValueError):     # no descriptor (a buffer in memory)
        known = 0
    if known > cap:
        return None
    raw = fh.read(cap + 1)
    return None if len(raw) > cap else raw


def _refuse_special(p: Path, expected: str) -> None:
    """Refuse (:class:`InputFileError`) a path that exists and is neither a regular file nor
    a folder (whose read says so itself): a FIFO would block, ``/dev/zero`` be read until
    the memory ran out."""
    if p.exists() and not (p.is_file() or p.is_dir()):
        raise InputFileError(f"{p}: is not a regular file, expected {expected}")


MAX_JSON_BYTES = 256 * 2**20
"""Largest JSON file read (a 20,000-cell sweep's results.json is a few tens of MiB)."""


def read_json(path) -> Any:
    """Read a JSON file; a missing, malformed, too deeply nested or too large file, or one
    that is no regular file (a FIFO would block, ``/dev/zero`` fill the memory), raises
    :class:`InputFileError`."""
    p = Path(path)
    _refuse_special(p, "a JSON file")
    try:
        with open(p, "rb") as fh:
            raw = read_at_most(fh, MAX_JSON_BYTES)
        if raw is None:
            raise InputFileError(f"{p}: is larger than {MAX_JSON_BYTES // 2**20} MiB, "
                                 "not a JSON file fluxpilot wrote")
        return json.loads(raw.decode("utf-8"))
    except InputFileError:
        raise
    except FileNotFoundError:
        raise InputFileError(f"{p}: not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{p}: cannot be read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}, line {exc.lineno}: invalid JSON ({exc.msg})") from None
    except RecursionError:
        raise InputFileError(f"{p}: invalid JSON (nested too deeply)") from None
    except ValueError as exc:  # e.g. an integer of over 4300 digits
        raise InputFileError(f"{p}: invalid JSON ({str(exc)[:200]})") from None


def _check_npy_size(member, size: int) -> None:
    """Refuse (ValueError) an ``.npy`` member whose header's shape holds more bytes than the
    member's ``size``: numpy allocates the whole array before it reads, so a damaged header
    would run the memory out (745 GiB asked for by a 144-byte member) rather than fail."""
    fmt = np.lib.format
    read = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(
        fmt.read_magic(member))
    if read is None:          # a format numpy has no public header reader for: read_array's
        return
    shape, _, dtype = read(member)
    need = math.prod(shape) * dtype.itemsize
    if need > size:
        raise ValueError(f"its header's shape {shape} of {dtype} needs {need:,} bytes, and "
                         f"the member holds {size:,}")


def load_npz(path, *, max_bytes: int = MAX_ARRAY_BYTES) -> dict[str, np.ndarray]:
    """Read all arrays of an ``.npz`` archive without pickle.

    Parameters
    ----------
    path : path-like
    max_bytes : int
        Largest uncompressed array member the archive may hold (bytes); a larger one is
        refused before it is read.

    Returns
    -------
    dict of str to ndarray
        The arrays by name (``np.savez``'s keyword).

    Raises
    ------
    InputFileError
        Missing, unreadable, not a zip archive (a lone ``.npy`` is named as such), truncated
        or corrupt (a bad CRC), an array of Python objects, or a member over ``max_bytes``.
    """
    p = Path(path)
    _refuse_special(p, "an .npz array file")
    try:
        fh = open(p, "rb")
    except FileNotFoundError:
        raise InputFileError(f"{p}: not found") from None
    except IsADirectoryError:
        raise InputFileError(f"{p}: is a directory, expected an .npz array file") from None
    except OSError as exc:
        raise os_error(p, exc, "cannot be read") from None
    with fh:
        try:
            head = fh.read(6)
            fh.seek(0)
            if head == b"\x93NUMPY":
                raise InputFileError(f"{p}: is a single .npy array, expected an .npz archive of "
                                     "named arrays (numpy.savez)")
            out = {}
            with zipfile.ZipFile(fh) as zf:
                for info in zf.infolist():
                    if not info.filename.endswith(".npy"):
                        continue
                    if info.file_size > max_bytes:
                        raise InputFileError(
                            f"{p}: array {quote(info.filename[:-4])} holds {info.file_size:,} "
                            f"bytes, more than the {max_bytes:,} this file may hold")
                    with zf.open(info) as member:
                        _check_npy_size(member, info.file_size)
                    with zf.open(info) as member:
                        out[info.filename[:-4]] = np.lib.format.read_array(
                            member, allow_pickle=False)
            return out
        except InputFileError:
            raise
        # not MemoryError: a header that claims more than its member holds is refused above,
        # so running out of memory is the machine's, and the command says so (a sound
        # checkpoint had been called damaged, and replaced)
        except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, RuntimeError,
                NotImplementedError, RecursionError, SyntaxError, TypeError) as exc:
            why = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
            if isinstance(exc, ValueError) and "pickle" in why:
                why = "it holds Python objects, which fluxpilot never loads"
            raise InputFileError(f"{p}: not a readable .npz array file ({why})") from None
