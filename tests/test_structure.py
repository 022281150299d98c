"""Structure guards: no import cycle inside the package, one source per fact (the 30-s step,
the mixer names, the track units), and no pointer to a file outside the repository."""

from __future__ import annotations

import ast
import re
from pathlib import Path

SRC = Path(__file__).parents[1] / "src" / "vdmadrl"


def _module(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _top_level_imports(path: Path) -> set[str]:
    """vdmadrl modules imported at module level (not inside functions)."""
    tree = ast.parse(path.read_text())
    out: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("vdmadrl")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vdmadrl"):
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_no_import_cycle():
    """Module-level imports between vdmadrl modules form a DAG (a package's __init__ counts
    as importing what it imports)."""
    files = {_module(p): p for p in SRC.rglob("*.py")}
    _assert_acyclic({m: {i for i in _top_level_imports(p) if i in files and i != m}
                     for m, p in files.items()})


def _assert_acyclic(graph: dict[str, set[str]]) -> None:
    """Depth-first search of ``module -> modules it imports``; an AssertionError naming the
    first cycle found."""
    state: dict[str, int] = {}
    path: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(n):], n]))
            if n not in state:
                visit(n)
        path.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def _defining(pattern: str) -> list[str]:
    rx = re.compile(pattern, re.MULTILINE)
    return sorted(str(p.relative_to(SRC)) for p in SRC.rglob("*.py") if rx.search(p.read_text()))


def test_one_source_per_fact():
    # the control step: one constant, nothing else assigns a literal 30 s to a step name
    assert _defining(r"^STEP_S\b.*=") == ["signals.py"]
    assert _defining(r"^\s*(DT_S|_?STEP_S|dt_s|step_s)\s*(:\s*float)?\s*=\s*30(\.0)?\b") == ["signals.py"]
    # the mixer names: only the registry spells the seven keys out
    assert _defining(r"[\"']cw_qmix[\"'].*[\"']ow_qmix[\"']") == []
    assert _defining(r"_paper\(\"cw_qmix\"") == ["marl/registry.py"]
    assert _defining(r"[\"']CW-QMIX[\"']") == ["marl/registry.py"]
    # track units: the unit strings of the Orchestra tracks live in signals.py only
    assert _defining(r"mcg/mL") == ["signals.py"]                # VitalDB's own spelling
    assert _defining(r"TRACK_UNITS\s*(:[^=]*)?=") == ["signals.py"]


LAYERS: tuple[tuple[str, ...], ...] = (
    ("io", "signals", "seeds", "checks", "registry", "resources"),
    ("data", "stages"),
    ("physiology",),
    ("sim",),
    ("marl",),
    ("eval",),
    ("config",),
    ("commands",),
    ("pipeline",),
    ("cli",),
)
"""The package's floors, lowest first (``docs/ARCHITECTURE.md``): a module may import its own
floor and those below it, never one above."""


def _floor(module: str) -> int:
    """The floor of ``vdmadrl.<room>[...]`` (``vdmadrl`` itself: the top)."""
    parts = module.split(".")
    if len(parts) < 2:
        return len(LAYERS)
    for i, rooms in enumerate(LAYERS):
        if parts[1] in rooms:
            return i
    raise AssertionError(f"{module}: its room {parts[1]!r} is on no floor of LAYERS; add it")


def _all_imports(path: Path) -> list[tuple[int, str]]:
    """Every vdmadrl module ``path`` imports, at module level or inside a function, with
    the line."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("vdmadrl")]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vdmadrl"):
            out.append((node.lineno, node.module))
    return out


def test_no_import_runs_up_the_floors():
    """No module imports a module of a higher floor, at module level or inside a function
    (a function-level import upward is the back arrow that hides a cycle)."""
    bad = []
    for path in sorted(SRC.rglob("*.py")):
        here = _module(path)
        for line, target in _all_imports(path):
            if _floor(target) > _floor(here):
                bad.append(f"{path.relative_to(SRC.parent)}:{line}: {here} -> {target}")
    assert not bad, "imports up the floors:\n" + "\n".join(bad)


def test_floors_know_every_room():
    """Every top-level module and package of src/vdmadrl is on a floor."""
    for path in SRC.iterdir():
        if path.name.startswith(("_", ".")) or path.suffix not in (".py", ""):
            continue
        _floor(f"vdmadrl.{path.stem}")


def test_the_floor_check_fails_on_an_import_upward(tmp_path):
    """The check itself: a physiology module importing eval is caught."""
    f = tmp_path / "x.py"
    f.write_text("def f():\n    from vdmadrl.eval.policies import PIDPolicy\n")
    ((line, target),) = _all_imports(f)
    assert (line, target) == (2, "vdmadrl.eval.policies")
    assert _floor(target) > _floor("vdmadrl.physiology.x")


def test_no_cycle_through_function_level_imports():
    """The whole import graph, imports inside functions included, is a DAG: no function-level
    import hides a cycle that module-level imports would show."""
    files = {_module(p): p for p in SRC.rglob("*.py")}

    def resolve(target: str) -> str:  # ``from vdmadrl.x import name``: the module x
        while target and target not in files:
            target = target.rpartition(".")[0]
        return target

    _assert_acyclic({m: {resolve(t) for _, t in _all_imports(p)} - {m, ""}
                     for m, p in files.items()})


# --------------------------------------------------------------------------------------
# pointers: every file the code and the docs name is in the repository

ROOT = SRC.parents[1]

_SCANNED = (
    [*ROOT.joinpath("src").rglob("*.py"), *ROOT.joinpath("src").rglob("*.md"),
     *ROOT.joinpath("benchmarks").rglob("*.py"), *ROOT.joinpath("benchmarks").rglob("*.md"),
     *ROOT.joinpath("docs").rglob("*.md"), ROOT / "README.md", ROOT / "Makefile",
     *ROOT.joinpath("tests").rglob("*.py")]
)

_MD_NAME = re.compile(r"[\w./-]*\.md\b")
"""A Markdown file's name, with the path written before it (``docs/paper/README.md``)."""

_OUTSIDE = re.compile(r"[\w./-]*\bshared[/][\w./-]*")
"""A path through a ``shared`` folder: the developers' notes beside the checkout, which a
user's clone does not have."""

_GENERATED = re.compile(r"(^|/)(report\.md|tables\.md)$|\.report\.md$")
"""The names of what the commands write, which the docs name without the run folder that
holds them: ``report.md`` (``reproduce``, ``evaluate``), ``tables.md`` (``sim compare``) and
a dataset's ``FILE.report.md`` (``data prepare``)."""


def _resolves(name: str, where: Path) -> bool:
    """Whether ``name``, as written in the file ``where``, is a path in the repository:
    relative to the repository root, ``docs/``, the file's folder or any folder above it."""
    bases = [ROOT, ROOT / "docs", *[p for p in where.parents if ROOT in (p, *p.parents)]]
    return any((b / name).exists() and ROOT in (b / name).resolve().parents for b in bases)


def test_no_pointer_outside_the_repository():
    """Every ``.md`` file the code, the tests and the docs name (a section of a reference, a
    design note) is a file of the repository, or the name of a report the commands write;
    nothing names a path through a ``shared`` folder outside it."""
    bad: list[str] = []
    for path in sorted(_SCANNED):
        rel = path.relative_to(ROOT)
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            names = {m.group(0) for m in _OUTSIDE.finditer(line)}
            for m in _MD_NAME.finditer(line):
                url = m.group(0).startswith("//") or line[max(m.start() - 1, 0)] == ":"
                if not url and not m.group(0).endswith("/.md") and m.group(0) != ".md":
                    names.add(m.group(0))      # not a URL's path, not a bare suffix
            for name in sorted(names):
                name = name.rstrip(".").lstrip("/")
                if not (_GENERATED.search(name) or _resolves(name, path)):
                    bad.append(f"{rel}:{n}: {name}")
    assert not bad, "pointers to files that are not in the repository:\n" + "\n".join(bad)


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(md: Path) -> set[str]:
    out: set[str] = set()
    fenced = False
    for line in md.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)):
            slug, k = _slug(m.group(1)), 1
            while slug in out:
                slug, k = f"{_slug(m.group(1))}-{k}", k + 1
            out.add(slug)
    return out


def test_links_to_a_section_find_it():
    """A Markdown link to a section of a Markdown file, or of its own file (``(#anchor)``),
    names a heading that exists, so moving a section cannot leave a dead link."""
    bad = []
    link = re.compile(r"\]\(([^)\s#]*)#([^)\s]+)\)")
    for path in sorted(p for p in _SCANNED if p.suffix == ".md"):
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            for target, anchor in link.findall(line):
                if "://" in target:
                    continue
                md = (path.parent / target) if target else path
                if md.suffix == ".md" and md.exists() and anchor not in _anchors(md):
                    bad.append(f"{path.relative_to(ROOT)}:{n}: {target}#{anchor}")
    assert not bad, "links to sections that do not exist:\n" + "\n".join(bad)
