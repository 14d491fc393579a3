"""The house's shape, drawn from the code's own imports: no circles, data flowing one way."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "snnstudy"
#: What snnstudy.data may import from the rest of the package: the shared leaves only.
DATA_MAY_USE = {"snnstudy", "snnstudy.errors", "snnstudy.registry", "snnstudy.cbuild", "snnstudy.progress",
                "snnstudy.records", "snnstudy.redact", "snnstudy.hdf5", "snnstudy._shadow"}


def _graph() -> dict[str, set[str]]:
    mods = {}
    for f in PKG.rglob("*.py"):
        name = ".".join(f.relative_to(PKG.parent).with_suffix("").parts)
        mods[name.removesuffix(".__init__")] = f
    edges = {m: set() for m in mods}
    for m, f in mods.items():
        pkg = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):  # module-level and deferred imports alike
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                targets = [mod] + [f"{mod}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rsplit(".", 1)[0] if "." in t else ""
                # a module may import the package it lives in; a package's imports of its own
                # modules are edges (a cycle through a package's re-exports is still a cycle)
                if t and t != m and not m.startswith(t + "."):
                    edges[m].add(t)
    return edges


def _cycles(g):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g[v]:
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

    for v in g:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_data_imports_nothing_above_it():
    g = _graph()
    up = {m: sorted(t for t in ts if not t.startswith("snnstudy.data") and t not in DATA_MAY_USE)
          for m, ts in g.items() if m.startswith("snnstudy.data")}
    assert {m: t for m, t in up.items() if t} == {}


def test_reports_are_drawn_from_the_records_alone():
    g = _graph()
    for m in [m for m in g if m == "snnstudy.report" or m.startswith("snnstudy.report_")]:
        assert not {"snnstudy.study", "snnstudy.pipeline", "snnstudy.job", "snnstudy.arms"} & g[m], m


def test_report_imports_no_torch():
    """Writing a report reads records only: no torch, model or data (a subprocess: a clean import)."""
    import subprocess
    import sys

    code = "import sys, snnstudy.report; print(sorted(m for m in ('torch', 'snnstudy.arms', 'snnstudy.model.network') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_every_artifact_name_in_records_is_used():
    """Record names live in snnstudy.records and are written through it (not as literals)."""
    import re

    from snnstudy import records

    names = [n for n in dir(records) if re.fullmatch(r"[A-Z_]+_(ARTIFACT|PNG|CSV)", n)]
    code = "\n".join(f.read_text() for f in PKG.rglob("*.py") if f.name != "records.py")
    unused = [n for n in names if not re.search(rf"\b{n}\b", code)]
    assert names and unused == []


#: Modules of snnstudy/ over 500 lines, each with the reason it stays (none today).
LONG_MODULES: dict[str, str] = {}
#: Functions over 80 lines ("module:function"), each with the reason it stays (none today). C
#: kernels are not counted: a kernel's loop nest reads best whole.
LONG_FUNCTIONS: dict[str, str] = {}
MAX_MODULE_LINES, MAX_FUNCTION_LINES = 500, 80


def test_modules_and_functions_stay_short():
    """A module owns one thing and a function does one step: long ones are split, or listed
    above with their reason (and a listed one that got short is taken off the list)."""
    long_modules, long_functions = {}, {}
    for f in sorted(PKG.rglob("*.py")):
        name = str(f.relative_to(PKG.parent))
        text = f.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            long_modules[name] = len(text.splitlines())
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long_functions[f"{name}:{node.name}"] = length
    assert {m: n for m, n in long_modules.items() if m not in LONG_MODULES} == {}
    assert {fn: n for fn, n in long_functions.items() if fn not in LONG_FUNCTIONS} == {}
    assert set(LONG_MODULES) <= set(long_modules) and set(LONG_FUNCTIONS) <= set(long_functions)
