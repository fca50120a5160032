"""The docs toolchain: the reST -> Markdown converter, the built-site check, rendered maths."""

from __future__ import annotations

import ast
import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SITE = ROOT / "site"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod


rst = _load("rst_to_md")
check = _load("check_site")

INV = frozenset({"pkg.mod", "pkg.mod.Thing", "pkg.mod.Thing.run", "pkg.other.helper"})


class TestRstToMd:
    def ctx(self, **kw):
        return rst.Context(module="pkg.mod", inventory=INV, **kw)

    def test_inline_roles(self):
        text = (
            r"A :math:`\alpha_i` gain, :class:`~pkg.mod.Thing`, :func:`pkg.other.helper`, "
            ":meth:`Thing.run`, :data:`~torch.pi` and ``code``."
        )
        assert rst.convert_text(text, self.ctx()) == (
            r"A $\alpha_i$ gain, [`Thing`][pkg.mod.Thing], [`pkg.other.helper`][pkg.other.helper], "
            "[`Thing.run`][pkg.mod.Thing.run], `pi` and `code`."
        )

    def test_relative_and_titled_targets(self):
        ctx = self.ctx(cls="pkg.mod.Thing")
        assert rst.convert_text(":meth:`run`", ctx) == "[`run`][pkg.mod.Thing.run]"
        assert rst.convert_text(":func:`the helper <helper>`", ctx) == (
            "[`the helper`][pkg.other.helper]"
        )
        # not on the site: a plain code span, never a broken link
        assert rst.convert_text(":class:`torchrl.envs.EnvBase`", ctx) == "`torchrl.envs.EnvBase`"

    def test_math_directive_one_block_per_equation(self):
        text = "Intro:\n\n.. math::\n\n    a = b\n\n    c = d\n\nAfter."
        assert rst.convert_text(text, self.ctx()) == (
            "Intro:\n\n$$\na = b\n$$\n\n$$\nc = d\n$$\n\nAfter."
        )

    def test_math_directive_inline_content_and_indent(self):
        text = "    .. math:: x = 1,\n              y = 2\n    next"
        assert (
            rst.convert_text(text, self.ctx())
            == "    $$\n    x = 1,\n    y = 2\n    $$\n\n    next"
        )

    def test_literal_block_becomes_fence(self):
        text = "Usage::\n\n    python -m x\n\nDone."
        assert rst.convert_text(text, self.ctx()) == "Usage:\n\n```\npython -m x\n```\n\nDone."

    def test_code_is_untouched(self):
        text = (
            "Examples:\n    >>> f(':math:`x`', ``y``)\n    1\n\n"
            "```\n:class:`Z`\n```\n\n`:func:` stays and ``a`b`` stays"
        )
        assert rst.convert_text(text, self.ctx()) == text

    def test_example_with_doctest_becomes_examples(self):
        text = "Example:\n    >>> 1 + 1\n    2"
        assert rst.convert_text(text, self.ctx()).startswith("Examples:\n")

    def test_python_file_raw_string_and_idempotent(self, tmp_path):
        pkg = tmp_path / "pkg"
        pkg.mkdir()
        (pkg / "__init__.py").write_text("")
        src = (
            '"""Module with :math:`\\\\alpha` in a non-raw docstring."""\n\n\n'
            "class Thing:\n"
            '    """See :meth:`run`."""\n\n'
            "    def run(self):\n"
            "        '''Return ``1``.'''\n"
            "        return 1\n"
        )
        f = pkg / "mod.py"
        f.write_text(src)
        assert rst.convert_file(f, INV)
        out = f.read_text()
        assert out.startswith('r"""Module with $\\alpha$')
        tree = ast.parse(out)
        assert ast.get_docstring(tree) == r"Module with $\alpha$ in a non-raw docstring."
        cls = tree.body[1]
        assert ast.get_docstring(cls) == "See [`run`][pkg.mod.Thing.run]."
        assert ast.get_docstring(cls.body[1]) == "Return `1`."
        assert not rst.convert_file(f, INV)  # a second run changes nothing

    def test_inventory_round_trip(self, tmp_path):
        import zlib

        body = "pkg.mod py:module 1 api/#$ -\npkg.mod.Thing py:class 1 api/#$ -\n"
        head = b"# Sphinx inventory version 2\n# Project: x\n# Version: 0\n# zlib\n"
        p = tmp_path / "objects.inv"
        p.write_bytes(head + zlib.compress(body.encode()))
        assert rst.read_inventory(p) == {"pkg.mod", "pkg.mod.Thing"}


class TestCheckSite:
    def test_clean_page_passes(self):
        html = (
            '<script src="assets/vendor/katex/katex.min.js"></script><p>Gain '
            '<span class="arithmatex">\\(\\theta\\)</span> and <code>:math:`x`</code> '
            "cost 5 $ per kg.</p>"
        )
        assert check.check_page(html) == []

    @pytest.mark.parametrize(
        "snippet, kind",
        [
            ("<p>see :class:<code>Foo</code></p>", "reST role"),
            ("<p>.. math:: a = b</p>", "reST directive"),
            ("<p>raw \\(x\\) here</p>", "raw maths delimiter"),
            ("<p>cost $ x$ and $y$</p>", "unrendered $...$"),
            ('<script src="https://cdn.example/x.js"></script>', "network load"),
            ("<blockquote><blockquote><p>f()</p></blockquote></blockquote>", "doctest as quotes"),
        ],
    )
    def test_problem_is_flagged(self, snippet, kind):
        kinds = [k for k, _ in check.check_page(snippet)]
        assert kind in kinds

    def test_allow_list_and_strict(self, tmp_path, monkeypatch, capsys):
        site = tmp_path / "site"
        (site / "api").mkdir(parents=True)
        (site / "api" / "old.html").write_text("<p>:func:<code>f</code></p>")
        (site / "index.html").write_text("<p>fine</p>")
        katex = site / "assets" / "vendor" / "katex"
        (katex / "fonts").mkdir(parents=True)
        (katex / "katex.min.js").write_text("")
        (katex / "katex.min.css").write_text("")
        monkeypatch.delenv("DOCS_CHECK_ALLOW", raising=False)
        assert check.main([str(site)]) == 1
        assert "FAIL api/old.html: reST role" in capsys.readouterr().out
        assert check.main([str(site), "--allow", "api/*"]) == 0
        monkeypatch.setenv("DOCS_CHECK_ALLOW", "api/old.html")
        assert check.main([str(site)]) == 0


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def dump_dom(page: Path) -> str:
    """The page's DOM after its scripts ran, from disk, with every host unresolvable."""
    cmd = [
        _chromium(),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--no-first-run",
        "--host-resolver-rules=MAP * ~NOTFOUND",  # no network: maths must come from the site
        "--virtual-time-budget=5000",
        "--dump-dom",
        page.as_uri(),
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout


MATH_PAGES = ["concepts.html", "api/modules.html", "evaluation.html"]


class TestRenderedMaths:
    @pytest.mark.parametrize("page", MATH_PAGES)
    def test_katex_renders_every_formula_offline(self, page):
        if _chromium() is None:
            pytest.skip("chromium is not installed (apt-get install -y chromium)")
        path = SITE / page
        if not (path.exists() and (SITE / "assets/vendor/katex/katex.min.js").exists()):
            pytest.skip("the docs site is not built: run `make docs` first")
        dom = dump_dom(path)
        n_math = len(re.findall(r'class="arithmatex"', dom))
        n_katex = len(re.findall(r'class="katex"', dom))
        assert n_math > 0, f"{page} has no maths to render"
        # every arithmatex element now holds one KaTeX rendering, none of them an error
        assert n_katex == n_math, (page, n_katex, n_math)
        assert "katex-error" not in dom
        assert 'class="katex-html"' in dom
