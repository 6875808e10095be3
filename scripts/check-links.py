#!/usr/bin/env python3
"""Checks that every relative link and `#anchor` in README.md, docs/**/*.md and
client/python/README.md resolves: the file or folder exists, and an anchor matches a heading of
the page it points to, slugged as GitHub slugs headings. Prints `file:line: link: reason` for each
broken one and exits 1; exits 0 when all resolve.

    python3 scripts/check-links.py [--root DIR]   # the repository by default
    python3 scripts/check-links.py --self-test    # a broken link and anchor must fail, good ones pass

Standard library only.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import unicodedata
from collections.abc import Callable
from pathlib import Path
from urllib.parse import unquote

REPO = Path(__file__).resolve().parent.parent
# `[text](target)` and `![alt](target)`; a target may carry a title after a space.
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^ {0,3}(```|~~~)")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def pages(root: Path) -> list[Path]:
    """The pages checked: README.md, docs/**/*.md and client/python/README.md."""
    found = [root / "README.md", root / "client" / "python" / "README.md"]
    found += sorted((root / "docs").rglob("*.md"))
    return [p for p in found if p.is_file()]


def prose(text: str) -> str:
    """The page with fenced code blocks emptied and inline code blanked, line for line, so that
    a link's offset still gives its line (link texts may run over two lines)."""
    out: list[str] = []
    fence: str | None = None
    for line in text.splitlines():
        m = FENCE.match(line)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            out.append("")
        elif fence is None:
            out.append(re.sub(r"`[^`]*`", lambda c: "x" * len(c.group(0)), line))
        else:
            out.append("")
    return "\n".join(out)


def heading_text(raw: str) -> str:
    """A heading's text as GitHub renders it: link text kept, code kept without backticks."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", raw)
    text = re.sub(r"<[^>]+>", "", text)
    return text.replace("`", "").replace("*", "")


def slug(text: str) -> str:
    """GitHub's heading anchor: lower case, anything but word characters, hyphens and spaces
    dropped, spaces made hyphens."""
    kept = "".join(
        c for c in text.lower() if c in "- _" or unicodedata.category(c)[0] in "LMN" or unicodedata.category(c) == "Pc"
    )
    return kept.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading anchor of a page; a repeated slug gets `-1`, `-2`, ... as on GitHub."""
    seen: dict[str, int] = {}
    found: set[str] = set()
    fence: str | None = None
    for line in text.splitlines():
        m = FENCE.match(line)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            continue
        h = HEADING.match(line) if fence is None else None
        if not h:
            continue
        base = slug(heading_text(h.group(2)))
        n = seen.get(base, 0)
        seen[base] = n + 1
        found.add(base if n == 0 else f"{base}-{n}")
    return found


def broken(page: Path, target: str, anchors_of: Callable[[Path], set[str]]) -> str | None:
    """Why `target`, a link on `page`, does not resolve; None when it does or is absolute."""
    if SCHEME.match(target) or target.startswith("//"):
        return None  # absolute: not checked offline
    path_part, _, anchor = target.partition("#")
    dest = (page.parent / unquote(path_part)).resolve() if path_part else page
    if not dest.exists():
        return "no such file"
    if not anchor:
        return None
    if dest.is_dir() or dest.suffix.lower() != ".md":
        return "an anchor into a file that is not a Markdown page"
    if unquote(anchor) not in anchors_of(dest):
        return f"no heading `#{anchor}` in {dest.name}"
    return None


def check(root: Path) -> list[str]:
    """The broken links of the pages under `root`, as `file:line: link: reason`."""
    problems: list[str] = []
    cache: dict[Path, set[str]] = {}

    def anchors_of(page: Path) -> set[str]:
        if page not in cache:
            cache[page] = anchors(page.read_text(encoding="utf-8"))
        return cache[page]

    for page in pages(root):
        text = page.read_text(encoding="utf-8")
        where = page.relative_to(root)
        body = prose(text)
        for m in LINK.finditer(body):
            number = body.count("\n", 0, m.start(1)) + 1
            problem = broken(page, m.group(1), anchors_of)
            if problem:
                problems.append(f"{where}:{number}: {m.group(1)}: {problem}")
    return problems


def self_test() -> None:
    """A tiny tree with good links and broken ones: only the broken ones are reported, with
    their lines."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "docs" / "sub").mkdir(parents=True)
        (root / "README.md").write_text(
            "# Top\n"
            "[ok](docs/a.md) [ok](docs/a.md#the-papers-claims-one-by-one) [ok](#top) [ok](docs/sub/)\n"
            "[gone](docs/missing.md)\n"
            "[bad anchor](docs/a.md#no-such-heading)\n"
            "```sh\n[in code](nowhere.md)\n```\n"
            "`[inline](nowhere.md)` [web](https://example.org/x#y)\n"
            "[twice](docs/a.md#serving-prrd-serve-1) ![img](docs/sub/p.png)\n"
            "[anchor into a file](docs/sub/p.png#x)\n",
            encoding="utf-8",
        )
        (root / "docs" / "a.md").write_text(
            "# The paper's claims, one by one\n## Serving: `prrd serve`\n## Serving: `prrd serve`\n"
            "```\n# not a heading\n```\n[up](../README.md#top) [self](#not-a-heading)\n",
            encoding="utf-8",
        )
        (root / "docs" / "sub" / "p.png").write_bytes(b"")
        got = check(root)
        want = [
            "README.md:3: docs/missing.md: no such file",
            "README.md:4: docs/a.md#no-such-heading: no heading `#no-such-heading` in a.md",
            "README.md:10: docs/sub/p.png#x: an anchor into a file that is not a Markdown page",
            "docs/a.md:7: #not-a-heading: no heading `#not-a-heading` in a.md",
        ]
        if got != want:
            sys.exit("check-links self-test failed:\n  got  " + "\n       ".join(got) + "\n  want " + "\n       ".join(want))
    assert slug(heading_text("The 2-D map (`layout=grid`), 10 seeds, all seven methods")) == (
        "the-2-d-map-layoutgrid-10-seeds-all-seven-methods"
    )
    assert slug(heading_text("The swimming reward (`inner_reward`, not the paper's)")) == (
        "the-swimming-reward-inner_reward-not-the-papers"
    )
    print("check-links self-test: broken links and anchors are reported, good ones are not")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=REPO, help="the repository (default: this one)")
    parser.add_argument("--self-test", action="store_true", help="check the checker on a tiny tree, then the repository")
    args = parser.parse_args()
    if args.self_test:
        self_test()
    problems = check(args.root.resolve())
    for p in problems:
        print(p, file=sys.stderr)
    if problems:
        print(f"check-links: {len(problems)} broken link(s)", file=sys.stderr)
        return 1
    print(f"check-links: every relative link and anchor of {len(pages(args.root.resolve()))} pages resolves")
    return 0


if __name__ == "__main__":
    sys.exit(main())
