"""README.md and the pages under docs/: links that resolve, no internal tracker numbers, a short
README, a reading order that lists every page, and every `ilctrack` command shown in a ```sh
block one that the command line accepts (its command, its options and how many arguments).

The tutorials' commands and the Python examples are run as written elsewhere
(tests/test_session.py, tests/test_api.py, tests/test_session_api.py); this file checks the
commands that cannot run as shown (`my.yaml`, `results/<stamp>-ilc_qp`, a Dask scheduler)."""

import re
import shlex
from pathlib import Path

import pytest
import typer

from ilctrack.cli.app import app
from tests.conftest import DOC_PAGES, ROOT, page_with

LINK = re.compile(r"\]\(([^)\s]+)\)")  # [text](target) and ![alt](target)
SHELL_OPERATORS = {">", ">>", "<", "|", "&&", "||", ";", "2>", "&"}


def page_id(path: Path) -> str:
    return str(path.relative_to(ROOT))


def anchors(text: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    found = set()
    for heading in re.findall(r"^#+ (.*)$", strip_code(text), re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        found.add(slug)
    return found


def strip_code(text: str) -> str:
    """The text outside fenced code blocks (a '# comment' in a block is not a heading)."""
    return re.sub(r"```.*?```", "", text, flags=re.S)


@pytest.mark.parametrize("page", DOC_PAGES, ids=page_id)
def test_every_relative_link_and_image_names_a_file_and_heading_that_exist(page):
    text = page.read_text()
    for target in LINK.findall(strip_code(text)):
        if re.match(r"[a-z]+://|mailto:", target):
            continue
        path, _, anchor = target.partition("#")
        linked = (page.parent / path).resolve() if path else page
        assert linked.exists(), f"{page_id(page)} links to {target}, which does not exist"
        if anchor and linked.suffix == ".md":
            assert anchor in anchors(linked.read_text()), f"{page_id(page)}: no #{anchor}"


@pytest.mark.parametrize("page", DOC_PAGES, ids=page_id)
def test_no_page_cites_an_internal_issue_number(page):
    text = page.read_text()
    cited = re.findall(r"\bissue[- ]?\d+|\bissue's\b", text, re.I)
    assert not cited, f"{page_id(page)} cites {cited}"


def test_the_readme_is_short_and_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) < 200
    assert lines[2:6] == [
        "```sh",
        "make reproduce-paper   # creates .venv, installs ilctrack, regenerates every paper"
        " figure and table",
        "make test              # creates .venv if needed, runs the whole test suite",
        "```",
    ]


def test_the_reading_order_lists_every_page_once():
    order = (ROOT / "docs/README.md").read_text()
    listed = re.findall(r"^\s*\d+\. \[[^]]+\]\(([^)#]+)\)", order, re.M)
    pages = sorted(p.name for p in DOC_PAGES if p.parent.name == "docs" and p.name != "README.md")
    assert sorted(listed) == pages
    readme = (ROOT / "README.md").read_text()
    for name in pages:  # the README's links reach every page too
        assert f"(docs/{name})" in readme, name


def shown_commands() -> list[tuple[str, list[str]]]:
    """Every `ilctrack ...` line of a ```sh block on any page: (page, its arguments)."""
    commands = []
    for page in DOC_PAGES:
        for block in re.findall(r"```sh\n(.*?)```", page.read_text(), re.S):
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                if words and Path(words[0]).name == "ilctrack":
                    end = next((i for i, w in enumerate(words) if w in SHELL_OPERATORS), None)
                    commands.append((page_id(page), words[1:end]))
    return commands


COMMANDS = shown_commands()


def test_the_pages_show_the_commands():
    shown = {" ".join(words[:1]) for _, words in COMMANDS}
    assert {"run", "compare", "check-contraction", "sweep", "learn", "export"} <= shown


@pytest.mark.parametrize(
    "page,words", COMMANDS, ids=[f"{p}: {' '.join(w)[:60]}" for p, w in COMMANDS]
)
def test_every_shown_command_is_one_the_command_line_accepts(page, words):
    command = typer.main.get_command(app)
    path = []
    while isinstance(command, typer.core.TyperGroup):
        name = words[len(path)]
        assert name in command.commands, f"{page}: no command {' '.join([*path, name])}"
        command = command.commands[name]
        path.append(name)
    options = {opt: p for p in command.params for opt in (*p.opts, *p.secondary_opts)}
    arguments = [p for p in command.params if isinstance(p, typer.core.TyperArgument)]
    positional = []
    rest = iter(words[len(path) :])
    for word in rest:
        if not word.startswith("-") or word == "-":
            positional.append(word)
            continue
        name, has_value, _ = word.partition("=")
        assert name in options, f"{page}: `ilctrack {' '.join(path)}` has no option {name}"
        if not options[name].is_flag and not has_value:
            assert next(rest, None) is not None, f"{page}: {name} needs a value"
    takes_any = any(a.nargs == -1 for a in arguments)
    required = sum(a.required for a in arguments)
    assert required <= len(positional), f"{page}: {' '.join(words)}: an argument is missing"
    assert takes_any or len(positional) <= len(arguments), f"{page}: {' '.join(words)}"


def test_page_with_finds_one_page_and_refuses_a_marker_on_none():
    assert "make reproduce-paper" in page_with("# ilctrack\n")
    with pytest.raises(AssertionError, match="on 0 pages"):
        page_with("a marker that no page holds \x00")
