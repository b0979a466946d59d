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
