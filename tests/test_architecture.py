"""House rules, read from the source (ast): the package's import graph has no circle, and no
module reads another module's or object's underscore attributes."""
import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "koopctl"


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _type_checking_only(tree: ast.AST) -> set:
    """ids of the nodes inside ``if TYPE_CHECKING:`` blocks (hints, never run)."""
    skip = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test):
            for c in n.body:
                skip.update(id(x) for x in ast.walk(c))
    return skip


def import_graph(modules: dict[str, Path]) -> dict[str, set]:
    """module -> the koopctl modules it imports, anywhere in it (function-level imports count:
    they run too), except under ``if TYPE_CHECKING:``. ``from pkg import name`` points at the
    submodule ``pkg.name`` when there is one, else at ``pkg``."""
    graph = {}
    for mod, path in modules.items():
        tree = ast.parse(path.read_text())
        skip = _type_checking_only(tree)
        pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        deps = set()
        for n in ast.walk(tree):
            if id(n) in skip:
                continue
            if isinstance(n, ast.Import):
                deps.update(a.name for a in n.names)
            elif isinstance(n, ast.ImportFrom):
                if n.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (n.level - 1)]
                    target = ".".join(base + ([n.module] if n.module else []))
                else:
                    target = n.module or ""
                for a in n.names:
                    deps.add(f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target)
        graph[mod] = {d for d in deps if d in modules and d != mod}
    return graph


def cycles(graph: dict[str, set]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_circle_through_a_function_level_import():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_reads_relative_and_lazy_imports(tmp_path):
    (tmp_path / "koopctl" / "sub").mkdir(parents=True)
    (tmp_path / "koopctl" / "__init__.py").write_text("from .x import f\n")
    (tmp_path / "koopctl" / "x.py").write_text("def f():\n    from .sub import y\n")
    (tmp_path / "koopctl" / "sub" / "__init__.py").write_text("")
    (tmp_path / "koopctl" / "sub" / "y.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..x import f\nfrom .. import x\n")
    mods = {}
    for p in (tmp_path / "koopctl").rglob("*.py"):
        parts = list(p.relative_to(tmp_path).with_suffix("").parts)
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    g = import_graph(mods)
    assert g["koopctl"] == {"koopctl.x"} and g["koopctl.x"] == {"koopctl.sub.y"}
    assert g["koopctl.sub.y"] == {"koopctl.x"}      # the TYPE_CHECKING import does not count
    assert cycles(g) == [["koopctl.sub.y", "koopctl.x"]]


def test_koopctl_has_no_import_circle():
    found = cycles(import_graph(_modules()))
    assert not found, ("import circles (a module imports, possibly inside a function, one that "
                       f"imports it back): {found}")


# ----------------------------------------------------------------------------------- underscores
#: (file, expression) pairs allowed to read another object's underscore attribute, each for a
#: reason; shrink it, never grow it without one.
ALLOWED: set = set()   # empty: every entry became a public method or property (session 6)


def underscore_reads(path: Path) -> list[tuple[int, str]]:
    """``obj._x`` in ``path`` where obj is not ``self``, ``cls`` or ``super()`` (dunders excepted)."""
    out = []
    for n in ast.walk(ast.parse(path.read_text())):
        if not (isinstance(n, ast.Attribute) and n.attr.startswith("_")):
            continue
        if n.attr.startswith("__") and n.attr.endswith("__"):
            continue
        v = n.value
        if isinstance(v, ast.Name) and v.id in ("self", "cls"):
            continue
        if isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super":
            continue
        out.append((n.lineno, ast.unparse(n)))
    return out


def test_underscore_finder(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("class A:\n    def f(self, o):\n        self._a; super()._b; o.__dict__\n"
                 "        return o._c + self.q._d\n")
    assert sorted(e for _, e in underscore_reads(p)) == ["o._c", "self.q._d"]


def test_no_module_reads_another_objects_underscore_attributes():
    found, used = [], set()
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG).as_posix()
        for line, expr in underscore_reads(path):
            if (rel, expr) in ALLOWED:
                used.add((rel, expr))
            else:
                found.append(f"{rel}:{line}: {expr}")
    assert not found, ("reads of another object's underscore attributes (publish it, or move the "
                       "code to its owner): " + "; ".join(found))
    stale = sorted(ALLOWED - used)
    assert not stale, f"allow-list entries no longer needed (remove them): {stale}"


CODEGEN = sorted(p.name for p in (PKG / "controllers" / "codegen").glob("*.py"))


def test_codegen_is_the_split_package():
    assert set(CODEGEN) >= {"__init__.py", "build.py", "plugins.py", "compiled.py", "export.py"}


@pytest.mark.parametrize("name", CODEGEN)
def test_codegen_reads_no_underscore_attribute_at_all(name):
    """codegen works through the public protocol only: not even an allow-listed read."""
    assert underscore_reads(PKG / "controllers" / "codegen" / name) == []
