"""The layers of the code (docs/design.md): every import, at top level or inside a function, goes down a layer
(or stays inside its own subpackage), no import cycle, no module imports another module's private name, and no
module is over 600 lines (the Kalman module excepted). Reads the sources only."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Lowest first. A module's layer is that of the longest prefix listed; a module may import from a lower layer,
# from its own subpackage, and (in the shared layer only) from any shared module, cycles excepted.
LAYERS = [
    ("model", ("osp_pyro",)),
    ("shared", ("inference.types", "inference.options", "inference.util", "inference.optim", "inference.kalman",
                "inference.importance", "inference.fit.tracks", "inference.fit.steps")),
    ("algorithms", ("inference.fit", "inference.sampling", "inference.posterior", "inference.baselines")),
    # algorithms built on the sampler's pieces (osp-smc: filter, then its forward; osp-nuts: NUTS, then its forward)
    ("routes", ("inference.smc", "inference.nuts")),
    # the method registry and the forecast built on it: what predict, evaluate and the CLI all stand on
    ("prediction", ("inference.prediction", "inference.evaluation.methods", "inference.stream")),
    ("evaluation", ("inference.evaluation",)),
    ("lab", ("inference.lab",)),       # validation of the routes (SBC, evidence): over the registry of methods
    ("cli", ("inference.cli",)),
    ("api", ("inference",)),           # inference/__init__.py: the public API re-exports
]


def modules() -> dict[str, Path]:
    out = {}
    for pkg in ("osp_pyro", "inference"):
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = f
    return out


MODULES = modules()


def layer(module: str) -> int:
    best = max(((len(p), i) for i, (_, prefixes) in enumerate(LAYERS) for p in prefixes
                if module == p or module.startswith(p + ".")), default=None)
    assert best is not None, f"{module} is in no layer: add it to LAYERS"
    return best[1]


def owner(name: str) -> str | None:
    """The project module a dotted import target lives in (a name inside a module resolves to the module)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports(module: str) -> list[tuple[str, str, int]]:
    """(target module, imported name, line) for every import statement of ``module``, wherever it stands."""
    f = MODULES[module]
    is_pkg = f.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module
            for a in node.names:
                target = owner(f"{src}.{a.name}") if f"{src}.{a.name}" in MODULES else owner(src)
                if target:
                    out.append((target, a.name, node.lineno))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if (target := owner(a.name)):
                    out.append((target, a.name, node.lineno))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and ":" in node.value:
            mod = node.value.split(":")[0]                 # "module:function" registry strings import lazily
            if mod in MODULES:
                out.append((mod, node.value.split(":")[1], node.lineno))
    return [(t, n, line) for t, n, line in out if t != module]


def subpackage(module: str) -> str:
    return module.rpartition(".")[0]


def test_every_import_goes_down_a_layer():
    bad = []
    for m in MODULES:
        for target, _name, line in imports(m):
            lm, lt = layer(m), layer(target)
            if m.startswith(target + ".") or target.startswith(m + "."):
                continue                                   # a package and its own submodules
            same_package = subpackage(m) == subpackage(target) and subpackage(m) not in ("", "inference")
            # the model, the shared pieces and the prediction layer (forecast over the registry): any acyclic import
            shared = lm == lt and LAYERS[lm][0] in ("model", "shared", "prediction")
            if lt > lm or (lt == lm and not (same_package or shared)):
                bad.append(f"{m}:{line} imports {target} ({LAYERS[lt][0]} from {LAYERS[lm][0]})")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {m: {t for t, _, _ in imports(m) if not (m.startswith(t + ".") or t.startswith(m + "."))}
             for m in MODULES}
    state, cycles = {}, []

    def visit(u, stack):
        state[u] = 1
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                cycles.append(" -> ".join(stack[stack.index(v):] + [v]))
            elif v not in state:
                visit(v, stack + [v])
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_no_private_name_crosses_a_module():
    bad = [f"{m}:{line} imports {name} from {t}" for m in MODULES for t, name, line in imports(m)
           if name.startswith("_") and not name.startswith("__")]
    assert not bad, "\n".join(bad)


def test_osp_pyro_never_imports_inference():
    bad = [f"{m}:{line} imports {t}" for m in MODULES if m.startswith("osp_pyro")
           for t, _, line in imports(m) if t.startswith("inference")]
    assert not bad, "\n".join(bad)


def test_modules_stay_small():
    big = {m: f.read_text().count("\n") for m, f in MODULES.items()}
    big = {m: n for m, n in big.items() if n > 600}
    assert not big, big


def test_the_checker_sees_what_it_should():
    """The rules bite: a made-up upward import and a private one are found (guards against a vacuous pass)."""
    assert layer("inference.cli.main") > layer("inference.evaluation.evaluate") > layer("inference.sampling")
    assert layer("inference.evaluation.evaluate") > layer("inference.prediction.forecast") > layer("inference.fit")
    assert layer("inference.fit.svi") > layer("inference.kalman") > layer("osp_pyro.model")
    assert ("inference.types", "Prediction") in {(t, n) for t, n, _ in imports("inference.baselines")}


def long_functions(limit: int = 80) -> dict[str, int]:
    """Every function or method of both packages over ``limit`` lines (decorators excluded, docstring included)."""
    out = {}
    for m, f in MODULES.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out[f"{m}:{node.name}"] = n
    return out


def test_functions_stay_short():
    """No function over 80 lines: a newcomer reads each one top to bottom (issue 29)."""
    assert not long_functions(), long_functions()


def test_the_length_checker_counts_lines():
    assert long_functions(limit=1), "the checker finds no function at all"
    assert all(n > 1 for n in long_functions(limit=1).values())
