"""The "Using it from TorchRL" page's code runs: its ```python blocks, in order, as one script."""

import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "using-torchrl.md"


def python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_page_has_code_and_is_in_the_nav():
    blocks = python_blocks(PAGE.read_text())
    assert len(blocks) >= 6
    nav = (PAGE.parents[1] / "mkdocs.yml").read_text()
    assert "using-torchrl.md" in nav


def test_every_code_block_runs(capsys):
    namespace: dict = {"__name__": "docs_using_torchrl"}
    for i, block in enumerate(python_blocks(PAGE.read_text())):
        try:
            exec(compile(block, f"{PAGE.name}[block {i}]", "exec"), namespace)
        except Exception as e:  # name the block that failed
            raise AssertionError(f"block {i} of {PAGE.name} failed:\n{block}") from e
    out = capsys.readouterr().out
    assert "unknown override 'horizn'" in out
    assert "FilteredEnv" in out and "(INFEASIB" in out
