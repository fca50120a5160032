#!/usr/bin/env python3
r"""Rewrite reST markup in docstrings (and Markdown pages) as Markdown, in place.

mkdocstrings renders docstrings as Markdown, so reST roles and directives print as
literal text. This script converts, in the docstrings of the given Python files (every
bare string statement: module, class, function and attribute docstrings) and in the
given Markdown files:

- `:math:` roles to `$x$` and `.. math::` directives to `$$ ... $$` blocks (one block
  per equation: reST separates equations with blank lines);
- `:class:`, `:func:`, `:meth:`, `:mod:`, `:data:`, `:attr:`, `:obj:`, `:exc:`,
  `:const:` roles (with or without the `py:` domain, `~` and `title <target>` forms) to
  mkdocstrings cross-references `` [`C`][a.b.C] `` when the target is an object the site
  documents (listed in the site's `objects.inv`), else to a backticked name;
- double-backtick literals to single-backtick code (kept double when the text holds a
  backtick);
- reST literal blocks (a paragraph ending in `::` and an indented block) to fenced code;
- an `Example:` section holding doctests to `Examples:`, the Google-style section that
  griffe renders as code (it reads `Example:` as an admonition of quoted text).

Code is left alone: fenced blocks, doctest blocks (`>>>` up to the next blank line),
existing `$$` blocks and inline code spans. A docstring whose text gains a backslash is
written as a raw string (prefix `r`); every rewritten literal is checked to evaluate to
the converted text, and every rewritten file to parse. Running it twice changes nothing.

Usage (from the repository root; build the site first so that cross-references can be
checked against its inventory):

```bash
mkdocs build                      # writes site/objects.inv
python tools/rst_to_md.py --inventory site/objects.inv safe_metarl/**/*.py docs/**/*.md
```

Only the standard library is used.
"""

from __future__ import annotations

import argparse
import ast
import io
import re
import sys
import tokenize
import zlib
from dataclasses import dataclass, field
from pathlib import Path

PY_ROLES = {"class", "func", "meth", "mod", "data", "attr", "obj", "exc", "const", "type"}

# One alternation, scanned left to right, so that a role inside a code span (or a code
# span inside maths) is never touched.
TOKEN_RE = re.compile(
    r"(?P<role>:(?:py:)?(?P<name>[a-z]+):`(?P<body>[^`]+)`)"
    r"|(?P<dbl>``(?P<lit>(?:(?!``)[^\n]|\n(?![ \t]*\n))+?)``(?!`))"
    r"|(?P<code>(?P<ticks>`+)(?:(?!(?P=ticks)).)+?(?P=ticks))"
    r"|(?P<math>\$\$?(?:\\.|[^$\\])+?\$\$?)",
    re.DOTALL,
)
MATH_DIRECTIVE_RE = re.compile(r"^(?P<indent>[ \t]*)\.\.[ \t]+math::(?P<rest>.*)$")
FENCE_RE = re.compile(r"^[ \t]*(```+|~~~+)")
DIRECTIVE_RE = re.compile(r"^[ \t]*\.\.[ \t]+[\w:-]+::")
TITLE_TARGET_RE = re.compile(r"^(?P<title>.*?)\s*<(?P<target>[^<>]+)>$", re.DOTALL)


@dataclass
class Context:
    """Where a docstring lives, for resolving relative cross-reference targets."""

    module: str = ""
    cls: str = ""  # dotted path of the enclosing class, if any
    imports: dict[str, str] = field(default_factory=dict)
    inventory: frozenset[str] = frozenset()
    markdown: bool = False  # a Markdown page: no reST literal blocks to convert


# --------------------------------------------------------------------------- inventory
def read_inventory(path: Path) -> frozenset[str]:
    """The object names in a Sphinx `objects.inv` (version 2) file, as mkdocstrings writes it."""
    data = path.read_bytes()
    lines = data.split(b"\n", 4)
    if len(lines) < 5 or not lines[0].startswith(b"# Sphinx inventory version 2"):
        raise SystemExit(f"{path}: not a Sphinx inventory (version 2)")
    names = set()
    for line in zlib.decompress(lines[4]).decode().splitlines():
        m = re.match(r"(?x)(.+?)\s+(\S+:\S+)\s+(-?\d+)\s+(\S+)\s+(.*)", line)
        if m and m.group(2).startswith("py:"):
            names.add(m.group(1))
    return frozenset(names)


def resolve(target: str, ctx: Context) -> str | None:
    """The documented object a role's target names, or None when it is not on the site."""
    inv = ctx.inventory
    if not inv:
        return None
    t = target.lstrip(".")
    candidates = [t]
    if ctx.cls:
        candidates.append(f"{ctx.cls}.{t}")
    if ctx.module:
        candidates.append(f"{ctx.module}.{t}")
    head, _, tail = t.partition(".")
    if head in ctx.imports:
        candidates.append(ctx.imports[head] + (f".{tail}" if tail else ""))
    for c in candidates:
        if c in inv:
            return c
    suffix = [n for n in inv if n.endswith("." + t)]
    return suffix[0] if len(suffix) == 1 else None


# ------------------------------------------------------------------------ inline text
def code_span(text: str) -> str:
    """`text` as a Markdown code span (double backticks when it holds a backtick)."""
    if "`" not in text:
        return f"`{text}`"
    pad = " " if text.startswith("`") or text.endswith("`") else ""
    return f"``{pad}{text}{pad}``"


def convert_role(name: str, body: str, ctx: Context) -> str:
    if name == "math":
        tex = " ".join(body.split()) if "\n" in body else body.strip()
        return f"${tex}$"
    title = None
    m = TITLE_TARGET_RE.match(body)
    if m and m.group("title"):
        title, target = m.group("title").strip(), m.group("target").strip()
    else:
        target = body.strip()
    if name not in PY_ROLES:  # :ref:, :doc:, :term:...: no Markdown equivalent
        return code_span(title or target)
    link = not target.startswith("!")
    target = target.lstrip("!")
    short = target.startswith("~")
    target = target.lstrip("~")
    shown = title or (target.lstrip(".").rsplit(".", 1)[-1] if short else target.lstrip("."))
    full = resolve(target, ctx) if link else None
    return f"[{code_span(shown)}][{full}]" if full else code_span(shown)


def convert_inline(text: str, ctx: Context) -> str:
    def sub(m: re.Match) -> str:
        if m.group("role"):
            return convert_role(m.group("name"), m.group("body"), ctx)
        if m.group("dbl"):
            lit = m.group("lit")
            if lit.strip() != lit or "`" in lit:
                return m.group(0)
            return code_span(lit)
        return m.group(0)  # code spans and maths stay as they are

    return TOKEN_RE.sub(sub, text)


# ------------------------------------------------------------------------ block level
def indent_of(line: str) -> int:
    return len(line) - len(line.lstrip(" \t"))


def take_indented(lines: list[str], i: int, base: int) -> int:
    """Index just past the block of lines (blank or indented deeper than `base`) from i."""
    j = i
    while j < len(lines) and (not lines[j].strip() or indent_of(lines[j]) > base):
        j += 1
    while j > i and not lines[j - 1].strip():  # trailing blank lines are not the block's
        j -= 1
    return j


def dedent(block: list[str]) -> list[str]:
    width = min((indent_of(s) for s in block if s.strip()), default=0)
    return [s[width:] if s.strip() else "" for s in block]


def math_blocks(first: str, body: list[str], pad: str) -> list[str]:
    """`$$` blocks for a `.. math::` directive's text (one per blank-line-separated equation)."""
    content = ([first.strip()] if first.strip() else []) + dedent(body)
    while content and re.match(r"^:\w+:", content[0]):  # :label:, :nowrap: options
        content.pop(0)
    equations, cur = [], []
    for s in [*content, ""]:
        if s.strip():
            cur.append(s.rstrip())
        elif cur:
            equations.append(cur)
            cur = []
    out: list[str] = []
    for eq in equations:
        if out:
            out.append("")
        out += [f"{pad}$$", *[f"{pad}{s}" if s else "" for s in eq], f"{pad}$$"]
    return out


def convert_text(text: str, ctx: Context) -> str:
    """Convert one docstring's (or one page's) text."""
    lines = text.split("\n")
    for i, line in enumerate(lines):
        # Google style's doctest section is "Examples:"; griffe reads "Example:" as an
        # admonition, whose `>>>` lines Markdown then renders as nested block quotes.
        if line.strip() == "Example:":
            j = take_indented(lines, i + 1, indent_of(line))
            if any(s.strip().startswith(">>>") for s in lines[i + 1 : j]):
                lines[i] = line.replace("Example:", "Examples:")
    out: list[str] = []
    prose: list[str] = []

    def flush() -> None:
        if prose:
            out.extend(convert_inline("\n".join(prose), ctx).split("\n"))
            prose.clear()

    def blank_before() -> None:
        if out and out[-1].strip():
            out.append("")

    i = 0
    while i < len(lines):
        line = lines[i]
        stripped = line.strip()
        m = MATH_DIRECTIVE_RE.match(line)
        if m:
            flush()
            base = len(m.group("indent").expandtabs())
            j = take_indented(lines, i + 1, base)
            blank_before()
            out += math_blocks(m.group("rest"), lines[i + 1 : j], m.group("indent"))
            if j < len(lines) and lines[j].strip():
                out.append("")
            i = j
            continue
        fence = FENCE_RE.match(line)
        if fence or stripped.startswith(">>>") or stripped == "$$":
            flush()
            # copy code (or an existing maths block) verbatim up to its end
            if fence:
                mark = fence.group(1)
                j = i + 1
                while j < len(lines) and not lines[j].strip().startswith(mark):
                    j += 1
                j = min(j + 1, len(lines))
            elif stripped == "$$":
                j = i + 1
                while j < len(lines) and lines[j].strip() != "$$":
                    j += 1
                j = min(j + 1, len(lines))
            else:
                j = i
                while j < len(lines) and lines[j].strip():
                    j += 1
            out += lines[i:j]
            i = j
            continue
        if (
            not ctx.markdown
            and stripped.endswith("::")
            and not DIRECTIVE_RE.match(line)
            and i + 1 < len(lines)
        ):
            base = indent_of(line)
            k = i + 1
            while k < len(lines) and not lines[k].strip():
                k += 1
            j = take_indented(lines, k, base)
            if j > k and k < len(lines) and indent_of(lines[k]) > base:
                head = line.rstrip()
                if stripped == "::":
                    head = None
                elif head.endswith(" ::"):
                    head = head[:-3]
                else:
                    head = head[:-1]
                if head is not None:
                    prose.append(head)
                flush()
                pad = line[:base]
                blank_before()
                out += [f"{pad}```", *[f"{pad}{s}" if s else "" for s in dedent(lines[k:j])]]
                out.append(f"{pad}```")
                if j < len(lines) and lines[j].strip():
                    out.append("")
                i = j
                continue
        if not stripped:
            flush()
            out.append(line)
        else:
            prose.append(line)
        i += 1
    flush()
    return "\n".join(out)


# ------------------------------------------------------------------------ Python files
def module_name(path: Path) -> str:
    path = path.resolve()
    parts = [] if path.stem == "__init__" else [path.stem]
    d = path.parent
    while (d / "__init__.py").exists():
        parts.insert(0, d.name)
        d = d.parent
    return ".".join(parts)


def import_map(tree: ast.Module, module: str) -> dict[str, str]:
    """Local name -> dotted path, for the module's top-level imports."""
    names: dict[str, str] = {}
    package = module.split(".")
    for node in tree.body:
        if isinstance(node, ast.Import):
            for a in node.names:
                local = a.asname or a.name.split(".")[0]
                names[local] = a.name if a.asname else local
        elif isinstance(node, ast.ImportFrom):
            parts = package[: len(package) - node.level] if node.level else []
            base = ".".join([*parts, *([node.module] if node.module else [])])
            for a in node.names:
                names[a.asname or a.name] = f"{base}.{a.name}"
    return names


def string_statements(tree: ast.Module, module: str):
    """(Constant node, enclosing class path) for every bare string statement."""
    stack: list[tuple[ast.AST, str]] = [(tree, "")]
    while stack:
        node, cls = stack.pop()
        for child in ast.iter_child_nodes(node):
            if (
                isinstance(child, ast.Expr)
                and isinstance(child.value, ast.Constant)
                and isinstance(child.value.value, str)
            ):
                yield child.value, cls
            elif isinstance(child, ast.ClassDef):
                inner = f"{cls}.{child.name}" if cls else f"{module}.{child.name}"
                stack.append((child, inner))
            elif isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                stack.append((child, cls))
            elif isinstance(child, ast.stmt):
                stack.append((child, cls))  # if/try/with bodies


def literal(value: str, original: str) -> str:
    """A Python string literal for `value`, in `original`'s quote style where possible."""
    m = re.match(r"(?i)([rub]*)('''|\"\"\"|'|\")", original)
    prefix, quote = (m.group(1), m.group(2)) if m else ("", '"""')
    if "\n" in value and len(quote) == 1:
        quote = '"""'
    keep = prefix.replace("r", "").replace("R", "")
    raw = "r" if ("\\" in value or "r" in prefix.lower()) else ""
    candidates = [f"{keep}{raw}{quote}{value}{quote}"]
    esc = value.replace("\\", "\\\\").replace(quote[0], "\\" + quote[0])
    candidates.append(f"{keep}{quote}{esc}{quote}")
    for c in candidates:
        try:
            toks = [
                t
                for t in tokenize.generate_tokens(io.StringIO(c).readline)
                if t.type == tokenize.STRING
            ]
            if len(toks) == 1 and toks[0].string == c and ast.literal_eval(c) == value:
                return c
        except (SyntaxError, tokenize.TokenError, ValueError):
            continue
    raise ValueError(f"cannot write {value[:60]!r}... as a string literal")


def convert_python(src: str, path: Path, inventory: frozenset[str]) -> str:
    tree = ast.parse(src, filename=str(path))
    module = module_name(path)
    imports = import_map(tree, module)
    lines = src.splitlines(keepends=True)
    starts = [0]
    for s in lines:
        starts.append(starts[-1] + len(s))

    def offset(lineno: int, col: int) -> int:  # ast columns count UTF-8 bytes
        return starts[lineno - 1] + len(lines[lineno - 1].encode()[:col].decode())

    edits = []
    for node, cls in string_statements(tree, module):
        ctx = Context(module=module, cls=cls, imports=imports, inventory=inventory)
        new = convert_text(node.value, ctx)
        if new == node.value:
            continue
        a = offset(node.lineno, node.col_offset)
        b = offset(node.end_lineno, node.end_col_offset)
        edits.append((a, b, literal(new, src[a:b])))
    for a, b, text in sorted(edits, reverse=True):
        src = src[:a] + text + src[b:]
    ast.parse(src, filename=str(path))  # never write a file that does not parse
    return src


def convert_file(path: Path, inventory: frozenset[str]) -> bool:
    """Convert one file in place; True when it changed."""
    old = path.read_text(encoding="utf-8")
    if path.suffix == ".py":
        new = convert_python(old, path, inventory)
    elif path.suffix == ".md":
        new = convert_text(old, Context(inventory=inventory, markdown=True))
    else:
        raise SystemExit(f"{path}: expected a .py or .md file")
    if new != old:
        path.write_text(new, encoding="utf-8")
    return new != old


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", type=Path, help=".py and .md files to convert in place")
    p.add_argument(
        "--inventory",
        type=Path,
        default=Path("site/objects.inv"),
        help="the built site's objects.inv: roles whose target it lists become links "
        "(default: site/objects.inv; without it every role becomes a backticked name)",
    )
    p.add_argument(
        "--check", action="store_true", help="change nothing; exit 1 if a file would change"
    )
    args = p.parse_args(argv)
    inventory = frozenset()
    if args.inventory.exists():
        inventory = read_inventory(args.inventory)
    else:
        print(
            f"rst_to_md: no inventory at {args.inventory}: no cross-reference links",
            file=sys.stderr,
        )
    changed = []
    for path in args.files:
        if args.check:
            old = path.read_text(encoding="utf-8")
            new = (
                convert_python(old, path, inventory)
                if path.suffix == ".py"
                else convert_text(old, Context(inventory=inventory, markdown=True))
            )
            if new != old:
                changed.append(path)
        elif convert_file(path, inventory):
            changed.append(path)
    for path in changed:
        print(f"{'would convert' if args.check else 'converted'} {path}")
    return 1 if (args.check and changed) else 0


if __name__ == "__main__":
    sys.exit(main())
