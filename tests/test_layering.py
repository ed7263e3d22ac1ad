"""The engine's layering, read from its source with `ast`: no import cycles, no bpy, and no upward import of bench/."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENGINE = ROOT / "animamimic_addon"


def _module_name(path):
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path, name):
    """Absolute names of the modules `path` (module `name`) imports, relative imports resolved."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module
            out.add(prefix)
            out.update(f"{prefix}.{alias.name}" for alias in node.names)
    return out


def import_graph(root=ENGINE):
    """{module: set of engine modules it imports}; `from pkg import sub` counts as importing pkg.sub when sub is one."""
    files = {_module_name(p): p for p in root.rglob("*.py")}
    graph, external = {}, {}
    for name, path in files.items():
        names = _imports(path, name)
        graph[name] = {n for n in names if n in files and n != name}
        external[name] = {n for n in names if n not in files}
    return graph, external


def find_cycles(graph):
    """Strongly connected components with more than one module (Tarjan), each a sorted list."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _is_package_init(graph, a, b):
    """A package's __init__ importing its own submodules (and they it, for re-exports) is not a layering cycle."""
    return b.startswith(a + ".")


def _names_bench(module):
    parts = module.split(".")
    return any(parts[i:i + 2] == ["animamimic_addon", "bench"] for i in range(len(parts)))


def test_checker_finds_a_cycle():
    graph = {"x.a": {"x.b"}, "x.b": {"x.c"}, "x.c": {"x.a"}, "x.d": {"x.a"}}
    assert find_cycles(graph) == [["x.a", "x.b", "x.c"]]
    assert find_cycles({"x.a": {"x.b"}, "x.b": set()}) == []
    assert _names_bench("animamimic.animamimic_addon.bench.harness") and not _names_bench("animamimic_addon.benchy")


def test_engine_has_no_import_cycles():
    graph, _ = import_graph()
    # edges from a package's __init__ down into its own submodules are re-exports, not layering
    pruned = {a: {b for b in bs if not _is_package_init(graph, a, b)} for a, bs in graph.items()}
    assert find_cycles(pruned) == []


def test_engine_does_not_import_bpy():
    _, external = import_graph()
    offenders = {m for m, names in external.items() if any(n == "bpy" or n.startswith("bpy.") for n in names)}
    assert offenders == set()


def test_nothing_outside_bench_imports_bench():
    offenders = []
    for path in list(ENGINE.rglob("*.py")) + list(ROOT.glob("*.py")) + list((ROOT / "ops").rglob("*.py")) \
            + list((ROOT / "panels").rglob("*.py")):
        name = _module_name(path)
        if name.startswith("animamimic_addon.bench"):
            continue
        if any(_names_bench(n) for n in _imports(path, name)):
            offenders.append(name)
    assert offenders == []


# -- function length: a long function is a pipeline that has not been named step by step ----------------------------
MAX_FUNCTION_LINES = 100
# the longest functions allowed over the limit (at most two); each named "module:qualified name"
LONG_FUNCTIONS_ALLOWED: set = set()


def _is_gpu_kernel(fn) -> bool:
    """A Warp kernel or function (``@wp.kernel``, ``@wp.func``): one GPU program, not a pipeline step."""
    return any(ast.unparse(d).split("(")[0].rsplit(".", 1)[-1] in ("kernel", "func") for d in fn.decorator_list)


def function_lengths(source: str, module: str = "m") -> dict:
    """{"module:qualified name": lines from ``def`` (decorators excluded) to the function's last line}; nested
    functions are counted inside their parent and not listed on their own; GPU kernels are left out."""
    out = {}

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not _is_gpu_kernel(child):
                    out[f"{module}:{prefix}{child.name}"] = child.end_lineno - child.lineno + 1
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(ast.parse(source), "")
    return out


def _source_files():
    """Every Python file of the add-on, its scripts and the benchmarks (tests aside)."""
    return [p for folder in (ENGINE, ROOT / "ops", ROOT / "panels", ROOT / "benchmarks", ROOT / "demo")
            for p in folder.rglob("*.py")] + list(ROOT.glob("*.py"))


def test_function_length_counter():
    src = ("import warp as wp\n\n"
           "def outer():\n    def inner():\n        return 1\n    return inner\n\n"
           "class K:\n    def method(self):\n        x = 1\n        return x\n\n"
           "@wp.kernel\ndef kern(a: int):\n    pass\n")
    assert function_lengths(src) == {"m:outer": 4, "m:K.method": 3}


def test_no_function_over_100_lines_but_two():
    lengths = {}
    for path in _source_files():
        lengths.update(function_lengths(path.read_text(), _module_name(path)))
    long = {name for name, n in lengths.items() if n > MAX_FUNCTION_LINES}
    assert long <= LONG_FUNCTIONS_ALLOWED, sorted((lengths[n], n) for n in long - LONG_FUNCTIONS_ALLOWED)
    assert len(LONG_FUNCTIONS_ALLOWED) <= 2
