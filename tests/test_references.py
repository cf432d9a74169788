"""Every reference in the project's own text to a file or a document section must resolve inside the repository.

Scanned: the ``*.py`` files under pipeline/, stages/, tests/ and benchmarks/ (their comments and docstrings in
full; their other string literals for section citations and for paths into the shared spec or seed folders), and
README.md, docs/*.md and reports/**/*.md (every line).

What counts as a reference, and when it resolves:
  (a) a section citation, a markdown file name followed by a list of section signs with numbers (lists such as
      "3.1, 3.2", ranges such as "1.2-1.4" or "2-4"): the file must resolve as in (b) and carry each section as a
      numbered heading (``## 2. ...``, ``### 2.4 ...``). ``method.md`` and ``docs/method.md`` both resolve to
      docs/method.md. A bare section sign belongs to the last citation before it in the same comment, docstring
      or line; failing that, in a .py file to method.md, in a markdown file to that file itself.
  (b) a path-like token ending in ``.md``: it must exist relative to the repository root, to the citing file's
      folder, or as a file of that name in docs/.
  (c) in markdown, comments and docstrings, a relative path to a ``.py`` file whose first folder is a top-level
      folder of the repository (``benchmarks/stream.py``, ``stages/ops/pca.py``) must exist. Paths in other
      projects' layouts and bare file names are not checked.
  Outside the repository: paths that climb out of it, or into the shared folder beside it, are allowed only under
  shared/data (the optional benchmark-data folder); the shared spec and seed folders never. In a .py comment or
  docstring an absolute path fails too (system paths such as /dev/null or /tmp/x excepted); in markdown, where
  example paths are ordinary, only absolute paths into a workspace or home folder fail.

URLs are removed before matching, and dotted Python names (``stages.ops.pca``) never look like paths because a path
needs a ``/`` or a ``.md`` / ``.py`` ending. All failures are collected and reported in one assertion, each as
``file:line: missing target``.
"""
from __future__ import annotations

import io
import re
import tokenize
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PY_ROOTS = ("pipeline", "stages", "tests", "benchmarks")

# Every section docs/method.md must have: the numbering the code cites, kept identical to the method spec's.
REQUIRED_METHOD_SECTIONS = (
    "0", "1", "1.1", "1.2", "1.3", "1.4", "2", "2.1", "2.2", "2.3", "2.4", "2.5", "3", "3.1", "3.2", "3.3", "4",
    "5", "5.1", "5.2", "6", "7", "8", "9", *(f"9.{i}" for i in range(1, 14)), "10",
)

_URL = re.compile(r"\b[a-zA-Z][a-zA-Z0-9+.-]*://[^\s)>\]`'\"]*")
# A path-like token: optional ./ ../ / ~/ prefix, components of word characters, dots, plus and minus joined by
# slashes. It must start the text or follow a separator, so "<root>/stores" and "{tmp}/cache" are no paths.
_TOKEN = re.compile(r"(?<![^\s`'\"(\[{=:,;|*])((?:\.{1,2}/|/|~/)?(?:[\w.+-]+/)*[\w.+-]+)")
_NUMBER = r"\d+(?:\.\d+)*"
_REFS = rf"§\s*{_NUMBER}(?:\s*(?:,|-|–|/|\band\b|\bto\b|\bor\b)\s*§?\s*{_NUMBER}(?![\w/]))*"
# A citation: a document name ending in .md (then possibly "'s", a closing backtick or a markdown link target),
# then a § list.
_CITATION = re.compile(
    rf"(?<![\w./-])((?:[\w.+-]+/)*[\w+-][\w.+-]*\.md)(?:'s)?(?:`|\]\([^)\s]*\))?\s*\(?\s*({_REFS})")
_BARE = re.compile(rf"(?<![\w.])({_REFS})")
_HEADING = re.compile(rf"^#{{1,6}}\s+({_NUMBER})\.?(?:\s|$)")
_SYSTEM_PREFIXES = ("/dev/", "/proc/", "/sys/", "/tmp/", "/usr/", "/etc/", "/bin/", "/lib/", "/opt/", "/var/")
# absolute paths into a workspace or a home folder: never a reference a clone of the repository can follow
_PRIVATE = re.compile(r"^/(?:work|home|root|Users|mnt)/[\w.+-]")
# the shared folders beside the checkout that hold the sources of the docs, not data
_FORBIDDEN = ("shared/" + "spec", "shared/" + "seeds")


@dataclass(frozen=True)
class Failure:
    path: str
    line: int
    target: str

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: {self.target}"


@dataclass(frozen=True)
class Chunk:
    """One piece of text to scan: ``kind`` is "prose" (a comment, a docstring or a markdown line) or "code" (any
    other string literal of a .py file), ``line`` the 1-based line of the text's first line."""

    text: str
    line: int
    kind: str


def expand_refs(refs: str) -> list[str]:
    """Section numbers of a § list: '§1.2-1.4' -> 1.2, 1.3, 1.4; '§3.1/§3.2' -> 3.1, 3.2; '§2-4' -> 2, 3, 4."""
    out: list[str] = []
    parts = re.findall(rf"({_NUMBER})|(-|–|\bto\b)", refs)
    pending_range = False
    for number, dash in parts:
        if dash:
            pending_range = bool(out)
            continue
        if pending_range:
            start, end = out[-1].split("."), number.split(".")
            same_parent = len(start) == len(end) and start[:-1] == end[:-1]
            if same_parent and int(start[-1]) < int(end[-1]) <= int(start[-1]) + 50:
                prefix = ".".join(start[:-1])
                out += [f"{prefix}.{i}" if prefix else str(i) for i in range(int(start[-1]) + 1, int(end[-1]))]
            pending_range = False
        out.append(number)
    return out


def headings(path: Path) -> set[str]:
    """The numbered sections of a markdown file: '## 2. Data' -> '2', '### 2.4 Global' -> '2.4'."""
    found = set()
    in_fence = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
        elif not in_fence and (match := _HEADING.match(line)):
            found.add(match.group(1))
    return found


@dataclass
class Checker:
    """Resolves references against one repository root; ``check_file`` returns a file's failures."""

    root: Path
    _headings: dict[Path, set[str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.top_dirs = {p.name for p in self.root.iterdir() if p.is_dir() and not p.name.startswith(".")}

    # -- file collection -------------------------------------------------------------------------------------
    def scanned_files(self) -> list[Path]:
        files = []
        for top in PY_ROOTS:
            files += [p for p in (self.root / top).rglob("*.py") if "__pycache__" not in p.parts]
        files += [p for p in (self.root / "README.md",) if p.is_file()]
        files += sorted((self.root / "docs").glob("*.md"))
        files += sorted((self.root / "reports").rglob("*.md"))
        return sorted(set(files))

    # -- resolution ------------------------------------------------------------------------------------------
    def resolve_md(self, token: str, citing: Path) -> Path | None:
        candidates = [self.root / token, citing.parent / token, self.root / "docs" / Path(token).name]
        return next((c.resolve() for c in candidates if c.is_file()), None)

    def sections(self, doc: Path) -> set[str]:
        if doc not in self._headings:
            self._headings[doc] = headings(doc)
        return self._headings[doc]

    # -- text extraction -------------------------------------------------------------------------------------
    @staticmethod
    def python_chunks(source: str) -> list[Chunk]:
        """Comments and docstrings (any string that is a statement by itself) as prose, other strings as code."""
        chunks = []
        previous = tokenize.NEWLINE
        tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
        for i, tok in enumerate(tokens):
            if tok.type == tokenize.COMMENT:
                chunks.append(Chunk(tok.string, tok.start[0], "prose"))
                continue
            if tok.type in (tokenize.NL, tokenize.ENCODING):
                continue
            if tok.type == tokenize.STRING:
                following = next((t.type for t in tokens[i + 1:] if t.type not in (tokenize.NL, tokenize.COMMENT)),
                                 tokenize.ENDMARKER)
                standalone = previous in (tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT) and \
                    following in (tokenize.NEWLINE, tokenize.ENDMARKER)
                chunks.append(Chunk(tok.string, tok.start[0], "prose" if standalone else "code"))
            previous = tok.type
        return chunks

    # -- checks ----------------------------------------------------------------------------------------------
    def check_file(self, path: Path) -> list[Failure]:
        rel = path.relative_to(self.root).as_posix()
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []  # moved away between listing and reading; its new place is scanned on the next run
        if path.suffix == ".py":
            try:
                chunks = self.python_chunks(text)
            except (tokenize.TokenError, SyntaxError) as error:
                line = getattr(error, "lineno", None) or (error.args[1][0] if len(error.args) > 1 else 1)
                return [Failure(rel, line, f"cannot be tokenized, so its references were not checked ({error})")]
        else:
            chunks = [Chunk(line, number, "markdown") for number, line in enumerate(text.splitlines(), 1)]
        failures: list[Failure] = []
        for chunk in chunks:
            failures += self.check_chunk(chunk, path, rel)
        return failures

    def check_chunk(self, chunk: Chunk, path: Path, rel: str) -> list[Failure]:
        failures = []
        is_py = path.suffix == ".py"
        default_doc = "method.md" if is_py else None  # None: the markdown file itself
        current_doc = default_doc
        for offset, raw in enumerate(chunk.text.splitlines() or [""]):
            line_no = chunk.line + offset
            line = _URL.sub(" ", raw)
            if not is_py:
                current_doc = default_doc  # in markdown a citation's scope is its line
            failures += [Failure(rel, line_no, t) for t in self.check_citations(line, path, current_doc)]
            cited = list(_CITATION.finditer(line))
            if cited:
                current_doc = cited[-1].group(1)
            failures += [Failure(rel, line_no, t) for t in self.check_paths(line, path, chunk.kind)]
        return failures

    def check_citations(self, line: str, path: Path, current_doc: str | None) -> list[str]:
        missing = []
        spans = []
        for match in _CITATION.finditer(line):
            spans.append((match.start(2), match.end(2)))
            missing += self._check_sections(match.group(1), match.group(2), path)
        # bare § lists belong to the last citation before them on this line, else to ``current_doc``
        for match in _BARE.finditer(line):
            if any(start <= match.start(1) < end for start, end in spans):
                continue
            before = [m for m in _CITATION.finditer(line[:match.start(1)])]
            doc = before[-1].group(1) if before else current_doc
            if doc is None:
                doc = path.relative_to(self.root).as_posix()
            missing += self._check_sections(doc, match.group(1), path)
        return missing

    def outside(self, token: str, citing: Path) -> bool:
        """Whether a path token leaves the repository: absolute, home-relative, into the shared folder beside the
        checkout, or climbing above the root with ``../``. A markdown file's ``../`` starts at its own folder (link
        semantics); code comments write ``../`` from the repository root, as in "../shared/data beside the checkout"."""
        if token.startswith(("/", "~/", "shared/")):
            return True
        if token.startswith("../"):
            base = citing.parent if citing.suffix == ".md" else self.root
            return not (base / token).resolve().is_relative_to(self.root.resolve())
        return False

    def _check_sections(self, doc: str, refs: str, path: Path) -> list[str]:
        if self.outside(doc, path):
            return []  # reported by check_paths
        resolved = self.resolve_md(doc, path)
        if resolved is None:
            return [f"{doc} (cited with sections {', '.join(expand_refs(refs))}) does not exist"]
        have = self.sections(resolved)
        rel = resolved.relative_to(self.root.resolve()).as_posix()
        return [f"{doc} -> {rel} has no section {n}" for n in expand_refs(refs) if n not in have]

    def check_paths(self, line: str, path: Path, kind: str) -> list[str]:
        missing = []
        for match in _TOKEN.finditer(line):
            token = match.group(1).rstrip(".,:;")
            if any(name in token for name in _FORBIDDEN):
                missing.append(f"{token} (outside the repository: the shared spec and seed folders)")
                continue
            if _PRIVATE.match(token):
                missing.append(f"{token} (an absolute path outside the repository)")
                continue
            if kind == "code":
                continue  # other string literals: only the two checks above
            if self.outside(token, path):
                if _under_shared_data(token):
                    continue
                if token.startswith("/"):
                    if kind == "markdown" or token.startswith(_SYSTEM_PREFIXES) or token.count("/") < 2:
                        if not token.endswith((".md", ".py")):
                            continue
                missing.append(f"{token} (outside the repository)")
                continue
            if token.endswith(".md") and re.search(r"[\w+-]\.md$", token):
                if self.resolve_md(token, path) is None:
                    missing.append(f"{token} (no such file)")
            elif kind in ("markdown", "prose") and token.endswith(".py") and "/" in token:
                first = token.removeprefix("./").split("/", 1)[0]
                if first in self.top_dirs and not (self.root / token).is_file() and not (path.parent / token).is_file():
                    missing.append(f"{token} (no such file)")
        return missing


def _under_shared_data(token: str) -> bool:
    return (bool(re.match(r"(?:\.\./)+shared/data(?:/|$)", token)) or token.startswith("shared/data")
            or ("/shared/data/" in token and not _PRIVATE.match(token)))


def _report(failures: list[Failure]) -> str:
    return f"{len(failures)} reference(s) to missing files or sections:\n" + "\n".join(map(str, failures))


# ---------------------------------------------------------------------------------------------------------------


def test_references_resolve():
    checker = Checker(REPO)
    failures = [f for path in checker.scanned_files() for f in checker.check_file(path)]
    assert not failures, _report(failures)


def test_method_doc_keeps_the_cited_numbering():
    doc = REPO / "docs" / "method.md"
    assert doc.is_file(), "docs/method.md is missing"
    missing = [s for s in REQUIRED_METHOD_SECTIONS if s not in headings(doc)]
    assert not missing, f"docs/method.md lacks the numbered headings {missing}"


@pytest.mark.parametrize("refs, expected", [
    ("§2.4", ["2.4"]),
    ("§1.2-1.4", ["1.2", "1.3", "1.4"]),
    ("§9.2-§9.5", ["9.2", "9.3", "9.4", "9.5"]),
    ("§2-4", ["2", "3", "4"]),
    ("§3.1/§3.2", ["3.1", "3.2"]),
    ("§3.1, §3.2, §9.9", ["3.1", "3.2", "9.9"]),
    ("§2.3-3.1", ["2.3", "3.1"]),
])
def test_section_lists_expand(refs, expected):
    assert expand_refs(refs) == expected


def _fake_repo(root: Path) -> None:
    (root / "docs").mkdir()
    (root / "docs" / "method.md").write_text("# M\n## 2. Data\n### 2.4 Global\n```\n## 7. in a fence\n```\n")
    (root / "docs" / "protocol.md").write_text("## 1. Sampling\nSee §1 and §3.\nBack to [the readme](../README.md).\n")
    (root / "stages").mkdir()
    (root / "stages" / "real.py").write_text("x = 1\n")
    (root / "tests").mkdir()
    seeds = "shared/" + "seeds"
    (root / "stages" / "cited.py").write_text(
        '"""Module (method" ".md §2.4, docs/method.md §2 and §2.4).\n'
        "\n"
        "Later on: (§9.9), see docs/protocol.md §1; NOTES" ".md and spec/design" ".md.\n"
        '"""\n'
        "import os  # stages.ops.pca.frames, https://example.com/x/GONE" ".md, 1/2, <root>/stores/x, /dev/null\n"
        "# ../shared/data/pcpnet/a.xyz is read at run time; /wor" "k/shared/data/b.xyz is not ours\n"
        f"PATH = '../{seeds}/paper.txt'  # the literal fails, and so does this: method" ".md §7\n"
        "NAME = 'table1.md'\n"
        f"DESC = 'queries per shape (method" ".md §2.2)'\n"
        "# stages/real.py exists, stages/moved.py does not\n"
    )
    (root / "README.md").write_text(
        "Run `stages/real.py`, not `stages/gone.py`; SHS's `net/network.py` is theirs.\n"
        "Data may live in `../shared/data`; [protocol](docs/protocol.md#1) and [x](docs/missing.md).\n"
        "Cache `/tmp/cache`, root `/path/to/pcpnet`, but not /wor" "k/main/README.md.\n"
    )


def test_detector_catches_known_bad_references(tmp_path):
    _fake_repo(tmp_path)
    checker = Checker(tmp_path)
    failures = {str(f) for p in checker.scanned_files() for f in checker.check_file(p)}
    seeds = "shared/" + "seeds"
    expected = {
        # bare §9.9 in the docstring belongs to method.md, which has no 9.9
        "stages/cited.py:3: docs/method.md -> docs/method.md has no section 9.9",
        "stages/cited.py:3: NOTES.md (no such file)",
        "stages/cited.py:3: spec/design.md (no such file)",
        "stages/cited.py:6: /" "work/shared/data/b.xyz (an absolute path outside the repository)",
        f"stages/cited.py:7: ../{seeds}/paper.txt (outside the repository: the shared spec and seed folders)",
        "stages/cited.py:7: method.md -> docs/method.md has no section 7",
        "stages/cited.py:9: method.md -> docs/method.md has no section 2.2",
        "docs/protocol.md:2: docs/protocol.md -> docs/protocol.md has no section 3",
        "stages/cited.py:10: stages/moved.py (no such file)",
        "README.md:1: stages/gone.py (no such file)",
        "README.md:2: docs/missing.md (no such file)",
        "README.md:3: /" "work/main/README.md (an absolute path outside the repository)",
    }
    assert failures == expected, _report(sorted(failures, key=str))


def test_detector_passes_good_references(tmp_path):
    _fake_repo(tmp_path)
    checker = Checker(tmp_path)
    good = tmp_path / "stages" / "good.py"
    good.write_text('"""See docs/method.md §2.4 and docs/method.md §2, docs/protocol.md §1 (§1)."""\n'
                    "# np.linalg.eigh, a/b, https://github.com/o/r/blob/main/README" ".md, ../shared/data/x.xyz\n")
    assert checker.check_file(good) == []
    assert checker.check_file(tmp_path / "stages" / "real.py") == []
