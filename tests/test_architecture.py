"""The package's shape: no import circle, no import upwards through the layers (docs/architecture.md), and a command
line whose --help imports neither torch nor the simulators. Imports are read from the source with ``ast``, every one
of them: those at the top of a module and those inside its functions."""

import ast
import subprocess
import sys
from pathlib import Path

import casf

SRC = Path(casf.__file__).resolve().parent.parent

# Low to high: a module may import its own package and the packages of its layer's predecessors, never a package of
# its own layer or above. Derived from the code (docs/architecture.md says why each sits where it does).
LAYERS = (
    ("checks", "checkpoint_meta", "data", "eval", "deploy", "qp"),  # no casf import at all
    ("checkpoint",),
    ("fields",),
    ("handler", "robots"),
    ("shaping", "baselines"),  # the pullback shapes through a robot's kinematics: robots sits below shaping
    ("methods", "integrators"),
    ("policy",),
    ("envs", "arm"),
    ("bench",),
    ("plots",),
    ("cli",),
)
LAYER = {package: i for i, names in enumerate(LAYERS) for package in names}


def modules() -> dict[str, Path]:
    """Every casf module by its dotted name (a package by its own name)."""
    out = {}
    for path in (SRC / "casf").rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The casf modules ``name`` imports: ``from casf.x import y`` is casf.x.y where that is a module, else casf.x."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.split(".")[0] == "casf"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importing package
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            if base.split(".")[0] == "casf":
                found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names}
    return found


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(name, path, known) & set(known) for name, path in known.items()}


def top(module: str) -> str:
    """The first-level package (or module) of casf a module belongs to: casf.bench.lasa -> bench; casf -> casf."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "casf"


def test_every_package_has_a_layer():
    assert {top(m) for m in graph()} - {"casf"} == set(LAYER)


def test_no_import_circle_among_casf_modules():
    edges, state, stack, circles = graph(), {}, [], []

    def visit(module: str) -> None:
        state[module] = "open"
        stack.append(module)
        for target in sorted(edges[module]):
            if state.get(target) == "open":
                circles.append(" -> ".join(stack[stack.index(target):] + [target]))
            elif target not in state:
                visit(target)
        stack.pop()
        state[module] = "done"

    for module in sorted(edges):
        if module not in state:
            visit(module)
    assert not circles


def test_no_package_imports_upwards():
    upward = sorted(f"{m} imports {t}" for m, targets in graph().items() if top(m) != "casf" for t in targets
                    if top(m) != top(t) and LAYER.get(top(t), len(LAYERS)) >= LAYER[top(m)])
    assert not upward


def test_the_help_and_import_casf_load_no_torch_simulator_or_plotting():
    """`casf --help`, `casf bench lasa --help` and `import casf` as a new process runs them (the lazy public API)."""
    heavy = ("torch", "numpy", "mujoco", "matplotlib", "gym", "gymnasium", "gym_pusht", "pymunk", "scipy")
    probe = ("import sys\n"
             "import casf\n"
             "from casf.cli import main\n"
             "for argv in ([], ['--help'], ['bench', 'lasa', '--help'], ['bench', 'arm', '--help']):\n"
             "    try:\n"
             "        main(argv or ['--help'])\n"
             "    except SystemExit:\n"
             "        pass\n"
             f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=True)
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout[-2000:]


def test_the_public_api_resolves_lazily():
    names = {}
    exec("from casf import *", names)  # noqa: S102
    assert set(casf.__all__) <= set(names) and casf.__version__
    assert casf.CASF.__module__ == "casf.shaping.casf" and "Robot" in dir(casf)
