"""The README's Python snippets print what the README says they print, and its first commands
are what CI runs."""

import doctest
import re

from conftest import ROOT


def test_readme_python_blocks_print_what_they_show():
    """Every ```python block is a doctest: each result the README prints is compared."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    parser, runner = doctest.DocTestParser(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for k, block in enumerate(blocks):
        test = parser.get_doctest(block, {}, f"README.md block {k + 1}", "README.md", 0)
        assert test.examples, f"README.md block {k + 1} has no >>> examples"
        result = runner.run(test)
        assert result.failed == 0, f"README.md block {k + 1}: {result.failed} results differ"


def test_readme_starts_with_two_commands():
    text = (ROOT / "README.md").read_text()
    head = text[: text.index("## ")]
    commands = re.findall(r"```sh\n(.*?)\n```", head, flags=re.S)
    assert len(commands) == 2
    assert "pip install" in commands[0] and "pip install" in commands[1]
    assert "pytest" in commands[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert commands[1] in ci
