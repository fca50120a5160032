#!/usr/bin/env python3
"""Fail on markup that did not render in the built docs site (`make docs` runs this).

Scans the text of every `site/**/*.html` page outside code (`<code>`, `<pre>`,
`<script>`, `<style>`) and outside the maths that `pymdownx.arithmatex` marked up, and
reports:

- a reST role (`:math:`, `:class:`, `:func:`, `:meth:`, `:mod:`, `:data:`, `:attr:`...),
  a `.. math::` directive or a reST double-backtick literal;
- a raw `\\(` / `\\[` maths delimiter, or `$...$` / `$$` that arithmatex did not pick up
  (e.g. a space after the opening dollar);
- `>>>` doctest lines rendered as nested block quotes (outside an `Examples:` section);
- a script or stylesheet loaded from the network (the site must work offline), and a
  missing copy of KaTeX.

Pages matching an `--allow` glob (or one in the `DOCS_CHECK_ALLOW` environment variable,
comma-separated, e.g. `api/systems/*`) are reported but do not fail the check: that is
for pages whose docstrings are not converted yet. With no allow-list the check is strict.

Usage: `python tools/check_site.py site [--allow 'api/safety/*' ...]`
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import re
import sys
from html.parser import HTMLParser
from pathlib import Path

ROLES = "math|class|func|meth|mod|data|attr|obj|exc|const|ref|doc|term|any"
CHECKS = [
    ("reST role", re.compile(rf"(?<![\w:]):(?:py:)?(?:{ROLES}):(?=`)")),
    ("reST directive", re.compile(r"\.\.\s+(?:math|code-block|note|warning)::")),
    ("reST literal", re.compile(r"``[^`\s]")),
    ("raw maths delimiter", re.compile(r"\\[(\[]")),
    ("unrendered $$", re.compile(r"\$\$")),
    ("unrendered $...$", re.compile(r"(?<![\\$])\$(?=[^\s$])[^$\n]{1,200}?(?<=[^\s\\$])\$(?!\$)")),
]
SKIP_TAGS = {"code", "pre", "script", "style", "kbd", "samp", "textarea"}
VOID_TAGS = {"br", "img", "hr", "input", "meta", "link", "source", "wbr", "area", "col"}


class PageText(HTMLParser):
    """The page's visible prose: code becomes `` `...` ``, rendered maths becomes `<math>`."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.parts: list[str] = []
        self.stack: list[tuple[str, bool]] = []  # (tag, hides its content)
        self.remote: list[str] = []
        self.scripts: list[str] = []
        self.styles: list[str] = []

    @property
    def hidden(self) -> bool:
        return any(h for _, h in self.stack)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "script" and a.get("src"):
            self.scripts.append(a["src"])
            if re.match(r"(?i)(https?:)?//", a["src"]):
                self.remote.append(a["src"])
        if tag == "link" and "stylesheet" in (a.get("rel") or ""):
            self.styles.append(a.get("href") or "")
            if re.match(r"(?i)(https?:)?//", a.get("href") or ""):
                self.remote.append(a["href"])
        if tag in VOID_TAGS:
            return
        maths = "arithmatex" in (a.get("class") or "").split()
        hide = tag in SKIP_TAGS or maths
        if not self.hidden:
            if tag == "code":
                self.parts.append("`…`")
            elif maths:
                self.parts.append("<math>")
            elif tag in {"p", "div", "li", "td", "th", "dd", "dt", "h1", "h2", "h3", "h4"}:
                self.parts.append("\n")
        self.stack.append((tag, hide))

    def handle_endtag(self, tag):
        if tag in VOID_TAGS:
            return
        for i in range(len(self.stack) - 1, -1, -1):  # tolerate unclosed tags
            if self.stack[i][0] == tag:
                del self.stack[i:]
                break
        if not self.hidden and tag in {"p", "div", "li", "td", "th"}:
            self.parts.append("\n")

    def handle_data(self, data):
        if not self.hidden:
            self.parts.append(data)

    @property
    def text(self) -> str:
        return "".join(self.parts)


def check_page(html: str) -> list[tuple[str, str]]:
    """(kind, excerpt) for every problem in one page."""
    parser = PageText()
    parser.feed(html)
    text = parser.text
    problems = []
    for kind, rx in CHECKS:
        for m in rx.finditer(text):
            a, b = max(0, m.start() - 40), min(len(text), m.end() + 40)
            problems.append((kind, " ".join(text[a:b].split())))
    problems += [("network load", url) for url in parser.remote]
    if re.search(r"<blockquote>\s*<blockquote>", html):
        problems.append(("doctest as quotes", "`>>>` lines rendered as nested block quotes"))
    if "arithmatex" in html and not any(s.endswith("katex.min.js") for s in parser.scripts):
        problems.append(("maths without KaTeX", "the page has maths but loads no katex.min.js"))
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("site", type=Path, help="the built site directory")
    p.add_argument("--allow", action="append", default=[], help="page glob that may fail")
    args = p.parse_args(argv)
    allow = [g for g in args.allow if g]
    allow += [g.strip() for g in os.environ.get("DOCS_CHECK_ALLOW", "").split(",") if g.strip()]
    pages = sorted(args.site.rglob("*.html"))
    if not pages:
        print(f"check_site: no HTML pages under {args.site}: build the site first", file=sys.stderr)
        return 2
    failed = allowed = 0
    for page in pages:
        rel = page.relative_to(args.site).as_posix()
        problems = check_page(page.read_text(encoding="utf-8"))
        if not problems:
            continue
        ok = any(fnmatch.fnmatch(rel, g) for g in allow)
        allowed += len(problems) if ok else 0
        failed += 0 if ok else len(problems)
        label = "allowed" if ok else "FAIL"
        for kind, excerpt in problems[: 5 if ok else 50]:
            print(f"{label} {rel}: {kind}: {excerpt}")
        if len(problems) > (5 if ok else 50):
            print(f"{label} {rel}: ... {len(problems)} problems in all")
    katex = args.site / "assets" / "vendor" / "katex"
    for need in ("katex.min.js", "katex.min.css", "fonts"):
        if not (katex / need).exists():
            print(f"FAIL {katex / need} is missing: run `make docs` (it copies KaTeX from npm)")
            failed += 1
    print(
        f"check_site: {len(pages)} pages, {failed} problems"
        + (f", {allowed} allowed on {', '.join(allow)}" if allow else " (strict)")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
