"""The README's quickstart ("Shield your own TorchRL pipeline") runs as written and says what it claims."""

import contextlib
import io
import re


def _quickstart_blocks(root):
    text = (root / "README.md").read_text()
    section = text.split("## Shield your own TorchRL pipeline", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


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
