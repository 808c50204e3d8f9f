"""Input and output that fail early and survive kills: the file side of the command line.

* :func:`prepare_output_file` / :func:`prepare_output_dir` check an output path
  (and create its folders) *before* a command starts its work: a path under a
  file, a folder where a file is expected, a place that cannot be written
  (``/proc/...``, a read-only disk) is a :class:`~petic_env.errors.ConfigError`
  naming the argument, not a traceback after minutes of simulation.
* :func:`atomic_path`, :func:`atomic_write_text`, :func:`atomic_savefig` and
  :func:`atomic_copy` write to a temporary file in the same folder and rename it
  over the target (``os.replace``): a reader, or a rerun after ``kill -9``,
  sees the old file or the new one, never half of one.
* :func:`read_structured` reads a YAML or JSON file; a syntax error, a binary or
  an empty file is a :class:`~petic_env.errors.ConfigError` naming the file,
  line and column.
* :func:`run_command` runs a command's ``main``: a user error (``ConfigError``)
  is one line on stderr and exit code 2, Ctrl-C one line saying how to resume
  and exit code 130; any other exception is an internal error and keeps its
  traceback.
* A write that fails (full disk, permission, read-only file system) is an
  :class:`OutputError`, one line ``FIELD: cannot write PATH: REASON`` naming
  the argument the folder came from; the old file stays and no temporary is
  left.
* :func:`lock_output_dir` takes ``DIR/.petic.lock`` (``fcntl.flock``, not
  waiting) for the whole command, so a second run into the same folder is
  refused, and then removes the temporaries a killed run left there.
* :func:`output_session` (opened by :func:`run_command`) records the folders a
  command creates and its locks; when the command fails, the folders it
  created and left empty are removed again, and its locks are released.
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path
from typing import Any

from petic_env.errors import ConfigError, Interrupted

__all__ = ["LOCK_NAME", "MAX_STRUCTURED_BYTES", "MAX_STRUCTURED_DEPTH", "OutputError", "atomic_copy", "atomic_path",
           "atomic_savefig", "atomic_write_bytes", "atomic_write_text", "lock_output_dir", "output_field",
           "output_session", "prepare_output_dir", "prepare_output_file", "read_structured",
           "remove_stale_temporaries", "run_command", "with_output_session"]

_TMP_TAG = ".~petic."  # temporary files: ".<name>.~petic.<random>.tmp<suffix>"
LOCK_NAME = ".petic.lock"  # the lock file of an output folder (lock_output_dir); it stays after the run


class OutputError(ConfigError):
    """An output that could not be written (full disk, permission, read-only file system).

    Its message is ``FIELD: cannot write PATH: REASON``; ``field`` is the
    argument the folder came from (``--json``, ``--out``) when a
    :func:`prepare_output_file`/:func:`prepare_output_dir` of this process
    named it, else ``output``.

    Attributes
    ----------
    path : pathlib.Path
        The file that was being written.
    reason : str
        The operating system's words (``No space left on device``).
    errno : int or None
        The error number of the :class:`OSError`.
    """

    def __init__(self, field: str, path: str | os.PathLike[str], reason: str, errno_: int | None = None) -> None:
        self.path = Path(path)
        self.reason = reason
        self.errno = errno_
        super().__init__(field, f"cannot write {self.path}: {reason}")


# ---------------------------------------------------------------------- output sessions
@dataclass
class _Session:
    """What one command did to the file system: the folders it created, the fields of its outputs, its locks."""

    created: list[Path] = dc_field(default_factory=list)
    fields: dict[str, str] = dc_field(default_factory=dict)
    locks: list[str] = dc_field(default_factory=list)


_GLOBAL = _Session()  # outside any output_session (the Python API): fields only, nothing is cleaned up
_SESSION: contextvars.ContextVar[_Session | None] = contextvars.ContextVar("petic_output_session", default=None)


def _current() -> _Session:
    return _SESSION.get() or _GLOBAL


def _key(path: Path) -> str:
    return os.path.abspath(os.fspath(path))


def _remember_field(path: Path, field: str) -> None:
    _current().fields.setdefault(_key(path), field)
    if _current() is not _GLOBAL:
        _GLOBAL.fields[_key(path)] = field


def _field_of(path: str | os.PathLike[str]) -> str:
    """The argument an output path came from: the nearest prepared path at or above ``path``."""
    p = Path(_key(Path(path)))
    for table in (_current().fields, _GLOBAL.fields):
        for anc in (p, *p.parents):
            f = table.get(str(anc))
            if f is not None:
                return f
    return "output"


def output_field(path: str | os.PathLike[str], default: str) -> str:
    """The argument (``--out``, ``--cache``) a command prepared ``path`` or a folder above it from, else ``default``:
    the field a library function names in its errors, so that under the command line they name the option."""
    field = _field_of(path)
    return default if field == "output" else field


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def with_output_session(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Decorate a function that writes outputs (``train``, ``reproduce``) to run in an :func:`output_session`,
    so its locks are released when it returns also when it is called outside a command."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with output_session():
            return fn(*args, **kwargs)

    return wrapper


@contextlib.contextmanager
def output_session() -> Iterator[None]:
    """The file-system side of one command; nested sessions join the outer one.

    Inside it, :func:`prepare_output_file`/:func:`prepare_output_dir` record
    the folders they create and :func:`lock_output_dir` its locks. When the
    block ends, the locks are released; when it ends with an exception (a
    refused run, a failed write, Ctrl-C), the folders it created that are still
    empty (but for their lock file) are removed again, deepest first, so a
    refused run leaves nothing behind. Folders with files in them stay.
    """
    if _SESSION.get() is not None:
        yield
        return
    session = _Session()
    token = _SESSION.set(session)
    ok = False
    try:
        yield
        ok = True
    finally:
        _SESSION.reset(token)
        created = {_key(p) for p in session.created}
        for key in reversed(session.locks):
            _release(key, unlink=not ok and key in created)
        if not ok:
            for folder in sorted(session.created, key=lambda q: len(q.parts), reverse=True):
                with contextlib.suppress(OSError):
                    folder.rmdir()  # only an empty folder goes


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


_MODE = 0o666 & ~_umask()


def _as_path(path: Any, field: str, what: str) -> Path:
    if path is None or not isinstance(path, str | os.PathLike) or str(path) == "":
        raise ConfigError(field, f"expected {what}, got {path!r}")
    s = os.fspath(path)
    if "\x00" in str(s):
        raise ConfigError(field, f"expected {what}, got a path with a NUL character")
    return Path(s).expanduser()


def _exists(p: Path) -> bool:
    try:
        os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        return False
    return True


def _make_folder(folder: Path, field: str, target: Path) -> None:
    """Create ``folder`` (and parents) or raise naming what is in the way."""
    try:
        for anc in [folder, *folder.parents]:
            if _exists(anc):
                if not anc.is_dir():
                    if anc == target:
                        raise ConfigError(field, f"{anc} is a file; expected a folder")
                    raise ConfigError(field, f"{anc} is a file, so {target} cannot be created under it")
                break
        missing = [anc for anc in [folder, *folder.parents] if not _exists(anc)]
        folder.mkdir(parents=True, exist_ok=True)
        session = _SESSION.get()
        if session is not None:  # removed again if the command fails and leaves them empty
            session.created.extend(missing)
    except ConfigError:
        raise
    except OSError as exc:
        what = f"the folder {folder}" if folder == target else f"the folder {folder} for {target}"
        raise ConfigError(field, f"cannot create {what}: {exc.strerror or exc}") from None


def _probe(folder: Path, field: str, target: Path) -> None:
    """Create and remove a file in ``folder``: the only test of writability that root, ACLs and
    special file systems (``/proc``) all answer truthfully."""
    try:
        fd, name = tempfile.mkstemp(prefix=f".probe{_TMP_TAG}", dir=folder)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ConfigError(field, f"cannot write {target}: {folder} is not writable "
                          f"({exc.strerror or exc})") from None


def prepare_output_file(path: Any, field: str, suffixes: Sequence[str] | None = None) -> Path:
    """Check the output file ``path`` before the work starts and create its folder.

    Parameters
    ----------
    path
        The file to be written later (it may exist: it will be replaced).
    field
        The argument it came from (``--json``), named in the error.
    suffixes
        Accepted suffixes (``(".yaml", ".yml", ".json")``), or ``None`` for any.

    Raises
    ------
    ConfigError
        When the path is a folder, lies under a file, or its folder cannot be
        created or written.
    """
    p = _as_path(path, field, "a file path")
    if suffixes is not None and p.suffix.lower() not in suffixes:
        names = list(suffixes)
        listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
        raise ConfigError(field, f"expected a {listed} file, got {p.name!r}")
    try:
        if p.is_dir():
            raise ConfigError(field, f"{p} is a folder; expected a file name")
        if _exists(p) and not p.is_file():
            raise ConfigError(field, f"{p} exists and is not a regular file")
    except OSError as exc:  # e.g. a name too long
        raise ConfigError(field, f"cannot use {p}: {exc.strerror or exc}") from None
    _make_folder(p.parent, field, p)
    _probe(p.parent, field, p)
    _remember_field(p, field)
    return p


def prepare_output_dir(path: Any, field: str) -> Path:
    """Check (and create) the output folder ``path`` before the work starts; raises like
    :func:`prepare_output_file`."""
    p = _as_path(path, field, "a folder path")
    _make_folder(p, field, p)
    _probe(p, field, p)
    _remember_field(p, field)
    return p


# ---------------------------------------------------------------------- output folder locks
_HELD: dict[str, list[int]] = {}  # realpath of a locked folder -> [fd (-1: unlocked file system), count, pid]


def _holder(lock: str) -> str:
    try:
        with open(lock, encoding="ascii", errors="replace") as fh:
            pid = fh.read(32).strip()
    except OSError:
        pid = ""
    return pid if pid.isdigit() else "unknown"


def _acquire(folder: Path, field: str) -> str:
    import fcntl

    key = os.path.realpath(folder)
    held = _HELD.get(key)
    if held is not None and held[2] == os.getpid():  # this process holds it already: a nested command
        held[1] += 1
        return key
    lock = os.path.join(key, LOCK_NAME)
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, _MODE)
        except OSError as exc:
            raise OutputError(field, lock, _reason(exc), exc.errno) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise ConfigError(field, f"{folder} is in use by another petic run (pid {_holder(lock)}); wait for "
                              "it to finish or choose another folder") from None
        except OSError as exc:  # a file system without locks (ENOLCK): go on unlocked, say so
            os.close(fd)
            print(f"warning: cannot lock {folder} ({_reason(exc)}); a second run into it is not refused",
                  file=sys.stderr, flush=True)
            _HELD[key] = [-1, 1, os.getpid()]
            return key
        try:  # the file we locked must still be the one at the path (a finishing run may have removed it)
            same = os.path.samestat(os.fstat(fd), os.stat(lock))
        except OSError:
            same = False
        if same:
            break
        os.close(fd)
    with contextlib.suppress(OSError):  # the pid is for the message of a refused run; a full disk may refuse it
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = [fd, 1, os.getpid()]
    return key


def _release(key: str, unlink: bool = False) -> None:
    held = _HELD.get(key)
    if held is None or held[2] != os.getpid():
        return
    held[1] -= 1
    if held[1] > 0:
        return
    del _HELD[key]
    if held[0] >= 0:
        if unlink:  # still holding it: a run waiting on the old file sees it is gone and retries
            with contextlib.suppress(OSError):
                os.unlink(os.path.join(key, LOCK_NAME))
        os.close(held[0])


def lock_output_dir(folder: str | os.PathLike[str], field: str, subfolders: Sequence[str] = ()) -> Path:
    """Take the lock of the output folder ``folder`` for this command, then remove stale temporaries.

    The lock is ``fcntl.flock`` on ``FOLDER/.petic.lock``, not waiting: a
    second petic run into the same folder gets a
    :class:`~petic_env.errors.ConfigError` ``FIELD: FOLDER is in use by another
    petic run (pid N)`` and changes nothing. The lock is held until the
    :func:`output_session` ends (the command, under :func:`run_command`), or
    until the process exits outside one; the operating system releases it when
    a process dies, so a killed run never blocks the next one. A nested call of
    the same process for the same folder shares the lock. Once the lock is
    held, the temporaries in ``folder`` (and in ``subfolders`` of it that
    exist) belong to killed runs and are removed (:func:`remove_stale_temporaries`).

    Parameters
    ----------
    folder
        An existing output folder (:func:`prepare_output_dir` creates it).
    field
        The argument it came from (``--out``), named in the error.
    subfolders
        Folders under ``folder`` that the command writes (``("figures",)``).

    Returns
    -------
    pathlib.Path
        ``folder``.

    Raises
    ------
    ConfigError
        When another process holds the lock; an :class:`OutputError` when the
        lock file cannot be created.
    """
    folder = Path(folder)
    key = _acquire(folder, field)
    session = _SESSION.get()
    if session is not None:
        session.locks.append(key)
    for sub in (folder, *(folder / s for s in subfolders)):
        if sub.is_dir():
            remove_stale_temporaries(sub)
    return folder


# ---------------------------------------------------------------------- atomic writes
def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path next to ``path``; renamed over ``path`` when the block ends without error.

    The temporary name keeps the suffix (so ``savefig`` infers the format) and
    is removed on error; a ``kill -9`` can leave it behind, never a partial
    ``path`` (:func:`remove_stale_temporaries` cleans up). An :class:`OSError`
    while creating, writing (in the block) or renaming the temporary (a full
    disk, a permission, a read-only file system) is an :class:`OutputError`
    naming ``path``; the old ``path`` is left as it was.
    """
    path = Path(path)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}{_TMP_TAG}", suffix=f".tmp{path.suffix}", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise OutputError(_field_of(path), path, _reason(exc), exc.errno) from None
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, _MODE)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(exc, OSError):  # ENOSPC, EACCES, EROFS, ... while writing or renaming
            raise OutputError(_field_of(path), path, _reason(exc), exc.errno) from None
        raise
    _fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_savefig(fig: Any, path: str | os.PathLike[str], **kwargs: Any) -> None:
    """``fig.savefig(path, **kwargs)``, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", **kwargs)


def atomic_copy(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy the file ``src`` to ``dst`` atomically."""
    import shutil

    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def remove_stale_temporaries(folder: str | os.PathLike[str]) -> int:
    """Remove the temporary files a killed run left in ``folder`` (not in subfolders); returns how many."""
    n = 0
    for p in Path(folder).glob(f".*{_TMP_TAG}*"):
        with contextlib.suppress(OSError):
            p.unlink()
            n += 1
    return n


# ---------------------------------------------------------------------- structured input
#: Largest file :func:`read_structured` reads, in bytes (checked with ``os.stat`` before reading).
MAX_STRUCTURED_BYTES = 10 * 1024 * 1024
#: Deepest nesting of lists and mappings :func:`read_structured` accepts.
MAX_STRUCTURED_DEPTH = 64


def _line_col(data: bytes | str, pos: int) -> tuple[int, int]:
    nl = b"\n" if isinstance(data, bytes) else "\n"
    line = data.count(nl, 0, pos) + 1  # type: ignore[arg-type]
    col = pos - (data.rfind(nl, 0, pos) + 1) + 1  # type: ignore[arg-type]
    return line, col


class _Refused(Exception):
    """What the strict loaders refuse (an alias, a duplicate key, deep nesting), with its 0-based position."""

    def __init__(self, line: int | None, column: int | None, message: str) -> None:
        self.line, self.column, self.message = line, column, message
        super().__init__(message)

    def where(self, path: Path) -> str:
        return f"{path}:{self.line + 1}:{self.column + 1}" if self.line is not None and self.column is not None \
            else str(path)


def _short_key(key: Any) -> str:
    text = repr(key)
    return text if len(text) <= 60 else text[:60] + "..."


_STRICT_YAML: list[type] = []


def strict_yaml_loader() -> type:
    """The YAML loader of :func:`read_structured`: ``yaml.CSafeLoader`` (``SafeLoader`` without libyaml), stricter.

    * a key twice in one mapping is refused (naming the key and both lines), not "the last wins";
    * YAML 1.2 numbers with an exponent and no dot (``1e3``, ``-2E-5``) are floats, as in JSON (YAML 1.1
      reads them as strings); a quoted ``'1e3'`` stays a string, which a number field refuses.

    Anchors, aliases and nesting deeper than :data:`MAX_STRUCTURED_DEPTH` are refused by
    :func:`_check_yaml_events` on the event stream, before any node is composed (libyaml's composer
    cannot be overridden from Python).

    Returns
    -------
    type
        A subclass of ``yaml.CSafeLoader`` or ``yaml.SafeLoader``.
    """
    if _STRICT_YAML:
        return _STRICT_YAML[0]
    import re

    import yaml

    base = getattr(yaml, "CSafeLoader", None) or yaml.SafeLoader

    class StrictYAMLLoader(base):  # type: ignore[misc, valid-type]
        def construct_mapping(self, node: Any, deep: bool = False) -> dict[Any, Any]:
            if isinstance(node, yaml.MappingNode):
                self.flatten_mapping(node)
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                try:
                    first = seen.get(key)
                except TypeError:
                    raise yaml.constructor.ConstructorError("while constructing a mapping", node.start_mark,
                                                            "found unhashable key", key_node.start_mark) from None
                mark = key_node.start_mark
                if first is not None:
                    raise _Refused(mark.line, mark.column, f"duplicate key {_short_key(key)} (first at line "
                                   f"{first.line + 1}); each key may appear once in a mapping")
                seen[key] = mark
            return super().construct_mapping(node, deep=deep)

    StrictYAMLLoader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"^(?:[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+|[-+]?\.[0-9_]+[eE][-+]?[0-9]+)$"),
        list("-+0123456789."))
    _STRICT_YAML.append(StrictYAMLLoader)
    return StrictYAMLLoader


def _check_yaml_events(text: str, loader: type) -> None:
    """Refuse anchors, aliases and deep nesting, reading only the event stream (so an alias bomb costs nothing)."""
    import yaml

    parser = loader(text)
    try:
        depth = 0
        while parser.check_event():
            ev = parser.get_event()
            mark = ev.start_mark
            if isinstance(ev, yaml.AliasEvent):
                raise _Refused(mark.line, mark.column, f"YAML alias *{_short_key(ev.anchor)[1:-1]} refused: "
                               "anchors and aliases are not allowed (write the value out)")
            if getattr(ev, "anchor", None) is not None:
                raise _Refused(mark.line, mark.column, f"YAML anchor &{_short_key(ev.anchor)[1:-1]} refused: "
                               "anchors and aliases are not allowed (write the value out)")
            if isinstance(ev, yaml.SequenceStartEvent | yaml.MappingStartEvent):
                depth += 1
                if depth > MAX_STRUCTURED_DEPTH:
                    raise _Refused(mark.line, mark.column, f"nested too deeply (more than {MAX_STRUCTURED_DEPTH} "
                                   "levels of lists and mappings)")
            elif isinstance(ev, yaml.SequenceEndEvent | yaml.MappingEndEvent):
                depth -= 1
    finally:
        parser.dispose()


_JSON_TOKENS = r'"(?:[^"\\]|\\.)*"'  # a JSON string, skipped by the scans below


def _json_depth_error(text: str) -> _Refused | None:
    """Where ``text`` nests lists/objects deeper than :data:`MAX_STRUCTURED_DEPTH` (a scan in C, strings skipped)."""
    import re

    if text.count("[") + text.count("{") <= MAX_STRUCTURED_DEPTH:
        return None
    depth = 0
    for m in re.finditer(_JSON_TOKENS + r"|[\[{]|[\]}]", text):
        c = m.group()
        if c in "[{":
            depth += 1
            if depth > MAX_STRUCTURED_DEPTH:
                line, col = _line_col(text, m.start())
                return _Refused(line - 1, col - 1, f"nested too deeply (more than {MAX_STRUCTURED_DEPTH} levels "
                                "of lists and objects)")
        elif c in "]}":
            depth -= 1
    return None


class _JSONConstant(Exception):
    pass


class _JSONDuplicate(Exception):
    def __init__(self, key: str, start: int | None = None) -> None:
        self.key, self.start = key, start
        super().__init__(key)


def _json_constant(name: str) -> Any:
    raise _JSONConstant(name)


def _json_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        seen: set[str] = set()
        for k, _ in pairs:
            if k in seen:
                raise _JSONDuplicate(k)
            seen.add(k)
    return d


def _json_duplicate_start(text: str) -> int | None:
    """Offset of the ``{`` of the first object with a duplicate key: a second, pure-Python parse (error path only),
    whose object parser knows where each object starts (``object_pairs_hook`` is not told)."""
    import json.decoder
    import json.scanner

    def parse_object(s_and_end: tuple[str, int], *args: Any, **kwargs: Any) -> Any:
        start = s_and_end[1] - 1

        def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
            try:
                return _json_pairs(pairs)
            except _JSONDuplicate as exc:
                raise _JSONDuplicate(exc.key, start) from None

        args = list(args)
        args[3] = hook  # (strict, scan_once, object_hook, object_pairs_hook, memo)
        return json.decoder.JSONObject(s_and_end, *args, **kwargs)

    dec = json.JSONDecoder(parse_constant=_json_constant)
    dec.parse_object = parse_object  # type: ignore[assignment]
    dec.scan_once = json.scanner.py_make_scanner(dec)  # type: ignore[assignment]
    try:
        dec.decode(text)
    except _JSONDuplicate as exc:
        return exc.start
    except (ValueError, RecursionError, _JSONConstant):
        return None
    return None


def _json_key_offsets(text: str, start: int, key: str) -> tuple[int, int] | None:
    """Offsets of the first two occurrences of ``key`` as a key of the JSON object whose ``{`` is at ``start``
    (a scan of that object's tokens, nested values skipped; error path only)."""
    import re

    colon = re.compile(r"\s*:")
    depth, found = 0, []
    for m in re.compile(_JSON_TOKENS + r"|[\[{]|[\]}]").finditer(text, start):
        c = m.group()
        if c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
            if depth == 0:
                break
        elif depth == 1 and colon.match(text, m.end()):
            try:
                name = json.loads(c)
            except ValueError:
                continue
            if name == key:
                found.append(m.start())
                if len(found) == 2:
                    return found[0], found[1]
    return None


def _read_json(text: str, path: Path) -> Any:
    import re

    refused = _json_depth_error(text)
    if refused is not None:
        raise refused
    try:
        return json.loads(text, object_pairs_hook=_json_pairs, parse_constant=_json_constant)
    except _JSONConstant as exc:
        m = next((m for m in re.finditer(_JSON_TOKENS + r"|(-?Infinity|NaN)", text) if m.group(1)), None)
        line, col = _line_col(text, m.start()) if m is not None else (None, None)
        raise _Refused(None if line is None else line - 1, None if col is None else col - 1,
                       f"{exc} is not JSON (a number must be finite; NaN and Infinity are refused)") from None
    except _JSONDuplicate as exc:
        start = _json_duplicate_start(text)
        if start is None:
            raise _Refused(None, None, f"duplicate key {_short_key(exc.key)} in a JSON object; each key may "
                           "appear once") from None
        offsets = _json_key_offsets(text, start, exc.key)
        if offsets is None:  # not met: a key the scan cannot see (never seen); name the object
            line, col = _line_col(text, start)
            raise _Refused(line - 1, col - 1, f"duplicate key {_short_key(exc.key)} in the JSON object that "
                           "starts here; each key may appear once") from None
        first, _ = _line_col(text, offsets[0])
        line, col = _line_col(text, offsets[1])
        raise _Refused(line - 1, col - 1, f"duplicate key {_short_key(exc.key)} (first at line {first}); each key "
                       "may appear once in a JSON object") from None


def read_structured(path: str | os.PathLike[str], field: str = "scenario") -> Any:
    """The data of a ``.yaml``/``.yml`` or ``.json`` file, read strictly.

    A file larger than :data:`MAX_STRUCTURED_BYTES` is refused before it is read; YAML anchors and
    aliases (the "billion laughs" bomb), a key twice in one mapping, nesting deeper than
    :data:`MAX_STRUCTURED_DEPTH` and JSON's ``NaN``/``Infinity`` are refused. YAML is read with
    :func:`strict_yaml_loader` (libyaml when available).

    Parameters
    ----------
    path
        The file.
    field
        The argument it came from, named in the error (``scenario``).

    Returns
    -------
    Any
        The parsed data (not ``None``).

    Raises
    ------
    ConfigError
        ``field`` with ``FILE:LINE:COLUMN`` (where there is one) and what is wrong, for a missing,
        unreadable, too large, binary (not UTF-8), syntactically wrong or empty file, and for the
        refusals above.
    """
    import stat

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".yaml", ".yml", ".json"):
        raise ConfigError(field, f"expected a .yaml, .yml or .json file, got {path.name!r}")
    limit = MAX_STRUCTURED_BYTES
    try:
        if path.is_dir():
            raise ConfigError(field, f"{path} is a folder; expected a .yaml or .json file")
        st = os.stat(path)
        if stat.S_ISREG(st.st_mode) and st.st_size > limit:
            raise ConfigError(field, f"{path} is {st.st_size} bytes, more than the limit of {limit} bytes "
                              "(MAX_STRUCTURED_BYTES) for a YAML or JSON file; it was not read")
        with open(path, "rb") as fh:  # at most limit + 1 bytes, whatever the file is (a device, a growing file)
            raw = fh.read(limit + 1)
    except FileNotFoundError:
        raise ConfigError(field, f"file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(field, f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > limit:
        raise ConfigError(field, f"{path} holds more than the limit of {limit} bytes (MAX_STRUCTURED_BYTES) for a "
                          "YAML or JSON file; reading stopped there")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, col = _line_col(raw, exc.start)
        raise ConfigError(field, f"{path}:{line}:{col}: not a text file (byte 0x{raw[exc.start]:02x} is not "
                          "UTF-8); expected YAML or JSON") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        if suffix == ".json":
            try:
                data = _read_json(text, path)
            except json.JSONDecodeError as exc:
                raise ConfigError(field, f"{path}:{exc.lineno}:{exc.colno}: JSON syntax error: {exc.msg}") from None
            except RecursionError:
                raise ConfigError(field, f"{path}: nested too deeply") from None
        else:
            data = _read_yaml(text, path, field)
    except _Refused as exc:
        raise ConfigError(field, f"{exc.where(path)}: {exc.message}") from None
    if data is None or (isinstance(data, str) and not data.strip()):
        raise ConfigError(field, f"{path} is empty; expected a mapping with at least the keys 'leader' and "
                          "'followers' (docs/scenario-format.md)")
    return data


def _read_yaml(text: str, path: Path, field: str) -> Any:
    import yaml

    loader = strict_yaml_loader()
    try:
        _check_yaml_events(text, loader)
        parser = loader(text)
        try:
            return parser.get_single_data()
        finally:
            parser.dispose()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
        what = " ".join(str(s) for s in (exc.context, exc.problem) if s)
        if "maximum nesting depth" in what:  # libyaml's own limit (1000), met while scanning ahead
            raise ConfigError(field, f"{where}: nested too deeply (more than {MAX_STRUCTURED_DEPTH} levels of "
                              "lists and mappings)") from None
        if isinstance(exc, yaml.constructor.ConstructorError):  # valid YAML the safe loader will not build
            if "could not determine a constructor for the tag" in what:
                tag = what.rsplit("tag ", 1)[-1]
                raise ConfigError(field, f"{where}: YAML tag {tag} refused: expected plain data (mappings, lists, "
                                  "strings, numbers, true/false, null)") from None
            raise ConfigError(field, f"{where}: YAML error: {what}") from None
        raise ConfigError(field, f"{where}: YAML syntax error: {what}") from None
    except yaml.reader.ReaderError as exc:
        pos = exc.position
        if getattr(yaml, "CSafeLoader", None) is not None and issubclass(loader, yaml.CSafeLoader):
            pos = len(text.encode("utf-8")[:pos].decode("utf-8", "ignore"))  # libyaml counts bytes
        line, col = _line_col(text, pos)
        ch = chr(exc.character) if isinstance(exc.character, int) else str(exc.character)
        raise ConfigError(field, f"{path}:{line}:{col}: YAML does not allow the character {ch!r} "
                          f"(U+{ord(ch[:1] or ' '):04X})") from None
    except yaml.YAMLError as exc:
        raise ConfigError(field, f"{path}: YAML error: {exc}") from None
    except RecursionError:
        raise ConfigError(field, f"{path}: nested too deeply") from None


# ---------------------------------------------------------------------- commands
#: errors of a write that are never a bug: full disk, quota, file too large, read-only file system
_WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS})


def run_command(main: Callable[[], int | None], prog: str) -> int:
    """Run ``main()`` as a command: its exit code, 2 on a user error, 130 on Ctrl-C.

    A :class:`~petic_env.errors.ConfigError` is printed as one line
    ``PROG: error: FIELD: MESSAGE``; Ctrl-C as one line with the way to
    resume (:class:`~petic_env.errors.Interrupted`). An :class:`OSError`
    of a full disk, a quota or a read-only file system that escaped the
    atomic helpers (a library writing its own files) is one line too. Every
    other exception propagates with its traceback: it is a bug, not a usage
    error. The command runs in an :func:`output_session`: its locks are
    released when it ends, and the folders it created are removed when it
    fails and left them empty.
    """
    try:
        with output_session():
            return int(main() or 0)
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except OSError as exc:
        if exc.errno not in _WRITE_ERRNOS:
            raise
        # a write outside the atomic helpers (a library's own log or checkpoint file): still one line
        target = exc.filename if exc.filename is not None else "an output file"
        field = _field_of(exc.filename) if exc.filename is not None else "output"
        print(f"{prog}: error: {field}: cannot write {target}: {_reason(exc)}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt as exc:
        hint = exc.resume if isinstance(exc, Interrupted) else ""
        print(f"\n{prog}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr, flush=True)
        return 130
