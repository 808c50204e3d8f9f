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
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from petic_env.errors import ConfigError, Interrupted

__all__ = ["atomic_copy", "atomic_path", "atomic_savefig", "atomic_write_text", "prepare_output_dir",
           "prepare_output_file", "read_structured", "remove_stale_temporaries", "run_command"]

_TMP_TAG = ".~petic."  # temporary files: ".<name>.~petic.<random>.tmp<suffix>"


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
        folder.mkdir(parents=True, exist_ok=True)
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
    return p


def prepare_output_dir(path: Any, field: str) -> Path:
    """Check (and create) the output folder ``path`` before the work starts; raises like
    :func:`prepare_output_file`."""
    p = _as_path(path, field, "a folder path")
    _make_folder(p, field, p)
    _probe(p, field, p)
    return p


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
    ``path`` (:func:`remove_stale_temporaries` cleans up).
    """
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}{_TMP_TAG}", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, _MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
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
def _line_col(data: bytes | str, pos: int) -> tuple[int, int]:
    nl = b"\n" if isinstance(data, bytes) else "\n"
    line = data.count(nl, 0, pos) + 1  # type: ignore[arg-type]
    col = pos - (data.rfind(nl, 0, pos) + 1) + 1  # type: ignore[arg-type]
    return line, col


def read_structured(path: str | os.PathLike[str], field: str = "scenario") -> Any:
    """The data of a ``.yaml``/``.yml`` or ``.json`` file.

    Raises
    ------
    ConfigError
        ``field`` with ``FILE:LINE:COLUMN`` and what is wrong, for a missing,
        unreadable, binary (not UTF-8), syntactically wrong or empty file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".yaml", ".yml", ".json"):
        raise ConfigError(field, f"expected a .yaml, .yml or .json file, got {path.name!r}")
    try:
        if path.is_dir():
            raise ConfigError(field, f"{path} is a folder; expected a .yaml or .json file")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(field, f"file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(field, f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, col = _line_col(raw, exc.start)
        raise ConfigError(field, f"{path}:{line}:{col}: not a text file (byte 0x{raw[exc.start]:02x} is not "
                          "UTF-8); expected YAML or JSON") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(field, f"{path}:{exc.lineno}:{exc.colno}: JSON syntax error: {exc.msg}") from None
        except RecursionError:
            raise ConfigError(field, f"{path}: nested too deeply") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(path)
            what = " ".join(str(s) for s in (exc.context, exc.problem) if s)
            raise ConfigError(field, f"{where}: YAML syntax error: {what}") from None
        except yaml.reader.ReaderError as exc:
            line, col = _line_col(text, exc.position)
            ch = chr(exc.character) if isinstance(exc.character, int) else str(exc.character)
            raise ConfigError(field, f"{path}:{line}:{col}: YAML does not allow the character {ch!r} "
                              f"(U+{ord(ch[:1] or ' '):04X})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(field, f"{path}: YAML error: {exc}") from None
        except RecursionError:
            raise ConfigError(field, f"{path}: nested too deeply") from None
    if data is None or (isinstance(data, str) and not data.strip()):
        raise ConfigError(field, f"{path} is empty; expected a mapping with at least the keys 'leader' and "
                          "'followers' (docs/scenario-format.md)")
    return data


# ---------------------------------------------------------------------- commands
def run_command(main: Callable[[], int | None], prog: str) -> int:
    """Run ``main()`` as a command: its exit code, 2 on a user error, 130 on Ctrl-C.

    A :class:`~petic_env.errors.ConfigError` is printed as one line
    ``PROG: error: FIELD: MESSAGE``; Ctrl-C as one line with the way to
    resume (:class:`~petic_env.errors.Interrupted`). Every other exception
    propagates with its traceback: it is a bug, not a usage error.
    """
    try:
        return int(main() or 0)
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt as exc:
        hint = exc.resume if isinstance(exc, Interrupted) else ""
        print(f"\n{prog}: interrupted" + (f"; {hint}" if hint else ""), file=sys.stderr, flush=True)
        return 130
