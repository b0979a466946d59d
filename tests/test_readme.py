"""The README's quickstart ("Shield your own TorchRL pipeline") runs as written and says what it
claims; every Python block of docs/ runs too, and every relative link of the docs resolves."""

import contextlib
import io
import re
import textwrap
import traceback
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: an opening ```python fence (at any indentation, with an optional info string after the
#: language), the block's text and its closing fence
_PYTHON_FENCE = re.compile(r"^(?P<indent>[ \t]*)```python(?P<info>[^`\n]*)\n(?P<code>.*?)^(?P=indent)```[ \t]*$",
                           re.S | re.M)


class Block(NamedTuple):
    line: int           #: 1-based line of the opening fence
    markers: tuple      #: the words of the info string after "python", e.g. ("needs=vmas",)
    code: str


def _python_blocks(text: str) -> list:
    """The ```python blocks of a markdown text, in order."""
    return [Block(text.count("\n", 0, m.start()) + 1, tuple(m["info"].split()), textwrap.dedent(m["code"]))
            for m in _PYTHON_FENCE.finditer(text)]


def _quickstart_blocks(root):
    text = (root / "README.md").read_text()
    section = text.split("## Shield your own TorchRL pipeline", 1)[1].split("\n## ", 1)[0]
    return [block.code for block in _python_blocks(section)]


def test_the_quickstart_runs_and_the_reckless_policy_never_touches_an_obstacle(repo_root, one_thread):
    blocks = _quickstart_blocks(repo_root)
    assert len(blocks) == 2, "the quickstart has a transform block and a layer block"
    namespace, out = {}, io.StringIO()
    with contextlib.redirect_stdout(out):
        for block in blocks:
            exec(compile(block, "README.md", "exec"), namespace)
    printed = [line for line in out.getvalue().splitlines() if "[torchrl]" not in line]  # check_env_specs logs
    assert len(printed) == 3, printed
    contacts, slack_share, layer_line = printed
    assert contacts == "0"                      # the README's comment
    assert 0.0 <= float(slack_share) < 0.01     # reported, and rare
    assert layer_line == "torch.Size([8, 4, 2]) True"


def test_the_readme_stays_a_users_page(repo_root):
    assert len((repo_root / "README.md").read_text().splitlines()) <= 250


def _anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
    return text.replace(" ", "-")


def test_every_relative_link_in_the_docs_resolves(repo_root):
    """README.md, results/ and docs/: each relative link names a file of the repository, and each
    #anchor into a markdown file one of its headings."""
    pages = [repo_root / "README.md", *(repo_root / "docs").rglob("*.md"), *(repo_root / "results").rglob("*.md")]
    broken = []
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
                continue
            path, _, anchor = target.partition("#")
            file = page if not path else (page.parent / path).resolve()
            if not file.exists():
                broken.append(f"{page.relative_to(repo_root)}: {target} (no such file)")
            elif anchor and file.suffix == ".md":
                anchors = {_anchor(h) for h in re.findall(r"^#+ (.+)$", file.read_text(), re.M)}
                if anchor not in anchors:
                    broken.append(f"{page.relative_to(repo_root)}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


_DOC_PAGES = sorted(page for page in (ROOT / "docs").rglob("*.md") if _python_blocks(page.read_text()))


@pytest.mark.parametrize("page", _DOC_PAGES, ids=lambda page: page.relative_to(ROOT).as_posix())
def test_every_python_block_in_the_docs_runs(page, one_thread):
    """A page's ```python blocks run in order in one namespace, as the README's quickstart does.

    Markers, as words of the fence's info string after ``python``; use them sparingly, and prefer
    a block that runs:

    - ```` ```python no-run ````: the block is never run (an output listing, pseudo-code);
    - ```` ```python needs=MODULE ````: the block needs an optional extra (e.g. ``needs=vmas``);
      without it the page's test is skipped from that block on, as tests/integrations/ skip.

    Tracebacks give the page's own line numbers.
    """
    name = page.relative_to(ROOT).as_posix()
    namespace = {}
    for number, block in enumerate(_python_blocks(page.read_text()), 1):
        first = next((line.strip() for line in block.code.splitlines() if line.strip()), "")
        where = f"{name}, block {number} (line {block.line + 1}: {first!r})"
        unknown = [m for m in block.markers if m != "no-run" and not m.startswith("needs=")]
        assert not unknown, f"{where}: unknown marker(s) {unknown}; known are no-run and needs=MODULE"
        if "no-run" in block.markers:
            continue
        for marker in block.markers:
            module = marker.partition("=")[2]
            pytest.importorskip(module, reason=f"{where} needs {module}, an optional extra")
        try:
            exec(compile("\n" * block.line + block.code, name, "exec"), namespace)
        except Exception:
            pytest.fail(f"{where} failed:\n{traceback.format_exc()}", pytrace=False)
