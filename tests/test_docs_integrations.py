"""docs/integrations.md: every code block runs verbatim, in the environment that has its client.

Each fenced block of the page follows an HTML comment that says how it is checked::

    <!-- snippet: NAME needs=MODULE[,MODULE...] [slow] -->   run it (python: ``sys.executable -c``; bash: ``bash -c``)
    <!-- snippet: NAME ci -->                                every line is a command of ``.ci/run``

A block whose ``needs`` modules are not importable here is skipped with the reason (the default run, before
``.ci/run`` installs the clients); ``.ci/run`` runs this file in each client's environment (``-k NAME``
selects the snippets of one). Python blocks run in a scratch folder (what they write stays there), bash
blocks in the repository root, whose ``.venv/bin/python`` they name: they run only when that is the
interpreter running the tests. ``slow`` blocks (a measurement command) run under ``pytest -m slow`` only.
The subprocesses get ``OMP_NUM_THREADS=1`` unless it is set: on 2 shared cores, torch's thread pool made
BenchMARL's snippet 4x slower (53 s against 13 s, measured).
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "integrations.md"
CI = ROOT / ".ci" / "run"
MARKER = re.compile(r"<!--\s*snippet:\s*(?P<name>[\w-]+)(?P<opts>[^>]*?)\s*-->")
FENCE = re.compile(r"^```(?P<lang>\w*)\s*$")
TIMEOUT_S = 600  # a guard against a hang; the snippets take 5-60 s each on 2 shared cores


@dataclass(frozen=True)
class Snippet:
    """One fenced code block of the page and how it is checked.

    Attributes
    ----------
    name : str
        The marker's name (the test id).
    lang : str
        The fence's info string: ``python`` or ``bash``.
    code : str
        The block's text, verbatim.
    needs : tuple[str, ...]
        Modules that must be importable to run it.
    ci : bool
        The block's lines are commands of ``.ci/run`` (checked there, not run here).
    slow : bool
        Runs under ``pytest -m slow`` only.
    line : int
        1-based line of the opening fence in the page.
    """

    name: str
    lang: str
    code: str
    needs: tuple[str, ...]
    ci: bool
    slow: bool
    line: int


def parse_snippets(text: str) -> tuple[list[Snippet], list[int]]:
    """The marked fenced blocks of a Markdown page, and the lines of the fences without a marker.

    Parameters
    ----------
    text : str
        The page.

    Returns
    -------
    tuple[list[Snippet], list[int]]
        The blocks that follow a ``<!-- snippet: ... -->`` line, in page order, and the 1-based lines of
        the opening fences of the blocks that do not.
    """
    lines = text.splitlines()
    snippets: list[Snippet] = []
    unmarked: list[int] = []
    i = 0
    while i < len(lines):
        fence = FENCE.match(lines[i])
        if fence is None:
            i += 1
            continue
        end = next((j for j in range(i + 1, len(lines)) if lines[j].strip() == "```"), None)
        if end is None:
            raise ValueError(f"{DOC.name}:{i + 1}: unclosed code block")
        marker = MARKER.fullmatch(lines[i - 1].strip()) if i > 0 else None
        if marker is None:
            unmarked.append(i + 1)
        else:
            opts = marker["opts"].split()
            needs = next((o.split("=", 1)[1].split(",") for o in opts if o.startswith("needs=")), [])
            snippets.append(Snippet(name=marker["name"], lang=fence["lang"], code="\n".join(lines[i + 1:end]) + "\n",
                                    needs=tuple(needs), ci="ci" in opts, slow="slow" in opts, line=i + 1))
        i = end + 1
    return snippets, unmarked


SNIPPETS, UNMARKED = parse_snippets(DOC.read_text(encoding="utf-8"))
RUNNABLE = [pytest.param(s, id=s.name, marks=[pytest.mark.slow] if s.slow else [])
            for s in SNIPPETS if not s.ci]


def test_every_block_is_marked_and_named_once():
    assert not UNMARKED, f"code blocks of {DOC.name} without a <!-- snippet: ... --> marker, lines {UNMARKED}"
    names = [s.name for s in SNIPPETS]
    assert len(names) == len(set(names)), names
    for s in SNIPPETS:
        assert s.lang in ("python", "bash"), f"{DOC.name}:{s.line}: unknown language {s.lang!r}"
        assert s.ci or s.needs, f"{DOC.name}:{s.line}: a runnable snippet names the modules it needs"
    # the page's runnable blocks: one per client with the default stack and its own environments
    assert {"torchrl", "benchmarl", "skrl", "tianshou", "agilerl"} <= set(names), names


def test_parser_sees_markers_fences_and_unmarked_blocks():
    page = ("text\n<!-- snippet: a needs=x,y slow -->\n```python\nprint(1)\n```\n\n```bash\necho\n```\n"
            "<!-- snippet: b ci -->\n```bash\nls\n```\n")
    snippets, unmarked = parse_snippets(page)
    assert [(s.name, s.lang, s.code, s.needs, s.ci, s.slow) for s in snippets] == [
        ("a", "python", "print(1)\n", ("x", "y"), False, True), ("b", "bash", "ls\n", (), True, False)]
    assert unmarked == [7]


def _ci_commands() -> set[str]:
    """The commands of ``.ci/run``: its lines split at ``&&``, whitespace-normalised."""
    commands = set()
    for line in CI.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            commands.update(" ".join(c.split()) for c in line.split("&&"))
    return commands


@pytest.mark.parametrize("snippet", [s for s in SNIPPETS if s.ci], ids=lambda s: s.name)
def test_ci_blocks_are_what_ci_runs(snippet: Snippet):
    """An install block is not run here (it installs packages): each of its commands is one ``.ci/run`` runs."""
    commands = _ci_commands()
    for line in snippet.code.splitlines():
        for command in line.split("&&"):
            command = " ".join(command.split())
            if command and not command.startswith("#"):
                assert command in commands, f"{DOC.name}:{snippet.line}: {command!r} is not a command of .ci/run"


@pytest.mark.parametrize("snippet", RUNNABLE)
def test_snippet_runs(snippet: Snippet, tmp_path: Path):
    for module in snippet.needs:
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"the {snippet.name} snippet needs {module}, not installed here (docs/integrations.md)")
    if snippet.lang == "python":
        argv, cwd = [sys.executable, "-c", snippet.code], tmp_path
    else:
        _require_repo_venv(snippet)
        argv, cwd = ["bash", "-euo", "pipefail", "-c", snippet.code], ROOT
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("MPLBACKEND", "Agg")
    try:
        proc = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"{DOC.name}:{snippet.line}: the {snippet.name} snippet ran over {TIMEOUT_S} s: {err}")
    assert proc.returncode == 0, (f"{DOC.name}:{snippet.line}: the {snippet.name} snippet exited with "
                                  f"{proc.returncode}\n--- stdout\n{proc.stdout[-3000:]}\n--- stderr\n"
                                  f"{proc.stderr[-6000:]}")


def _require_repo_venv(snippet: Snippet) -> None:
    """Skip a bash snippet whose interpreter (``.venv/bin/python`` etc.) is not the one running the tests."""
    for word in shlex.split(snippet.code, comments=True):
        if word.endswith("/bin/python"):
            named = (ROOT / word).parent.parent.resolve()
            if named != Path(sys.prefix).resolve():
                pytest.skip(f"the {snippet.name} snippet runs {word}; these tests run in {sys.prefix}")
