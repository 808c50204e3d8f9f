"""Property-based tests of the command-line layer: arbitrary argv for every ``petic`` sub-command.

The contract: an argument error is argparse's (exit 2) or one line ``PROG: error: FIELD: ...`` on
stderr with exit code 2, raised before any work; valid arguments reach the work. The work itself
(simulation, training, synthesis, ...) is replaced by a stub that stops the command, so the test
checks only the layer between argv and the work. No traceback, no other exception.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from unittest import mock

import pytest
from fuzzing import NUMBERS, SAFE_TEXT, fuzz_settings  # tests/ is on sys.path
from hypothesis import event, given
from hypothesis import strategies as st

from petic_env import cli


class Reached(Exception):
    """Raised by the stubs: the arguments were accepted and the work was about to start."""


def _stop(*_a, **_k):  # noqa: ANN002, ANN003, ANN202
    raise Reached


#: Where each sub-command's work starts (patched with :func:`_stop`).
WORK = {
    "simulate": ["petic_env.cli._run"],
    "example": ["petic_env.cli._run"],
    "scenario": [],  # show / export are the work, and cheap
    "check": ["petic_env.theory_cli.check_table"],
    "synthesize": ["petic_env.synthesis.synthesize"],
    "reproduce": ["petic_env.reproduce.reproduce"],
    "compare": ["train.compare.train_all"],
    "evaluate": ["train.evaluate.evaluate_policy"],
    "bench": ["benchmarks.__main__.run_all"],
    "train.ppo": ["train.ppo.learn_with_checkpoints"],           # python -m train.ppo
    "train.ppo_shared": ["train.ppo_shared.learn_with_checkpoints"],
}
DATACLASS_COMMANDS = ("compare", "evaluate", "train.ppo", "train.ppo_shared")


def _main(command: str, argv: list[str]) -> int:
    if command.startswith("train."):
        import importlib

        return importlib.import_module(command).main(argv)
    return cli.main([command, *argv])


def _parser(command: str):  # noqa: ANN202
    if command in DATACLASS_COMMANDS:
        import importlib

        from train.args import build_parser

        module = command if command.startswith("train.") else f"train.{command}"
        return build_parser(importlib.import_module(module).Args)
    parser = cli.build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices[command]


SPECIAL = st.sampled_from(["0", "-1", "1", "2", "1e9", "-0.5", "nan", "inf", "", "uav_ugv", "petic", "petic-delay",
                           "certified", "certified-delay", "fixed", "none", "x.yaml", "x.json", "out", "afile",
                           "afile/x.json", "/proc/x.json", "/proc/x/y", "local", "agent_trigger", "trigger",
                           "threshold", "petm", "petm:petic", "petm:", "always", "never", "runs"])
JUNK = st.one_of(SPECIAL, NUMBERS.map(str), SAFE_TEXT)


def _values(action) -> st.SearchStrategy[list[str]]:  # noqa: ANN001
    """Values for one option, mostly of its type (so most examples pass argparse and meet the checks)."""
    if action.nargs == 0:
        return st.just([])
    if action.choices:
        typed = st.sampled_from(sorted(map(str, action.choices)))
    elif action.type is int:
        typed = st.one_of(st.integers(-3, 300), st.integers(-10 ** 12, 10 ** 12)).map(str)
    elif action.type is float:
        typed = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-3, 3).map(str),
                          st.sampled_from(["1e-320", "1e308", "0.009", "-0.0", "0.5", "1.5"]))
    else:
        typed = st.one_of(SPECIAL, SAFE_TEXT)
    one = _weighted(typed, JUNK, 8)  # mostly of the option's type
    if action.nargs in ("+", "*"):
        return st.lists(one, min_size=1, max_size=3)
    if action.nargs == "?":
        return st.lists(one, max_size=1)
    return one.map(lambda v: [v])


def _weighted(common: st.SearchStrategy, rare: st.SearchStrategy, ratio: int) -> st.SearchStrategy:
    """``common`` ``ratio`` times out of ``ratio + 1``, else ``rare``."""
    return st.integers(0, ratio).flatmap(lambda k: rare if k == 0 else common)


def _option(action) -> st.SearchStrategy[list[str]]:  # noqa: ANN001
    name = action.option_strings[0]

    def join(v: list[str]) -> list[str]:  # --opt=VALUE, so a value starting with '-' stays a value
        return [f"{name}={v[0]}"] if len(v) == 1 and action.nargs is None else [name, *v]

    return _values(action).map(join)


def _argv(command: str) -> st.SearchStrategy[list[str]]:
    actions = [a for a in _parser(command)._actions if a.option_strings and "--help" not in a.option_strings]
    pair = st.sampled_from(actions).flatmap(_option)
    tokens = st.lists(_weighted(pair, JUNK.map(lambda v: [v]), 15), max_size=5).map(lambda ls: sum(ls, []))
    if command == "scenario":
        return st.tuples(st.sampled_from(["show", "export"]), tokens).map(lambda t: [t[0], *t[1]])
    return tokens


@contextlib.contextmanager
def _sandbox():
    """A temporary working directory holding a regular file ``afile`` (for paths under a file)."""
    old = os.getcwd()
    with tempfile.TemporaryDirectory() as d:
        os.chdir(d)
        open("afile", "w").close()
        try:
            yield d
        finally:
            os.chdir(old)


def _run(command: str, argv: list[str]) -> None:
    if command == "bench":
        pytest.importorskip("benchmarks.__main__")
    out, errs = io.StringIO(), io.StringIO()
    with _sandbox(), contextlib.ExitStack() as stack:
        for target in WORK[command]:
            stack.enter_context(mock.patch(target, _stop))
        stack.enter_context(contextlib.redirect_stdout(out))
        stack.enter_context(contextlib.redirect_stderr(errs))
        try:
            code = _main(command, argv)
        except Reached:
            event("reached the work")
            return
        except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
            event(f"argparse exit {exc.code}")
            assert exc.code in (0, 2), exc.code
            return
        finally:
            err = errs.getvalue()
            assert "Traceback" not in err
        event(f"exit {code}")
        if code == 2:
            lines = [ln for ln in err.splitlines() if ln and not ln.startswith("warning:")]
            assert len(lines) == 1 and ": error: " in lines[0], err
        else:
            assert code == 0, (code, err)


@pytest.mark.parametrize("command", sorted(WORK))
@fuzz_settings(40)
@given(data=st.data())
def test_arbitrary_argv(command, data):
    _run(command, data.draw(_argv(command), label="argv"))


@pytest.mark.parametrize("command, argv", [
    ("simulate", ["--paths", "5", "--horizon", "0.05"]),
    ("example", ["--paths", "5"]),
    ("check", ["--case", "petic-delay"]),
    ("synthesize", ["--maxiter", "3"]),
    ("reproduce", []),
    ("compare", ["--quick"]),
    ("evaluate", ["--policy", "never"]),
    ("train.ppo", ["--horizon", "0.45"]),
    ("train.ppo_shared", ["--horizon", "0.45"]),
])
def test_valid_arguments_reach_the_work(command, argv):
    """The stubs are reached by valid arguments: the fuzz test above can tell a rejection from a run."""
    with _sandbox(), contextlib.ExitStack() as stack:
        for target in WORK[command]:
            stack.enter_context(mock.patch(target, _stop))
        with pytest.raises(Reached):
            _main(command, argv)
