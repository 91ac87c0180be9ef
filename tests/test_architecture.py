"""The package's structure, read from its imports: folders by role, math at the bottom, no
circles, every module importable on its own."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "ilctrack"

# Each role package and the ones it may import at module level (lazy imports inside a
# function are allowed one way only: upward, for plotting and optional work).
# config.schema (the building blocks of every law's config) sits below the laws; the rest of
# config composes the laws' configs into one schema and validates by building the problem,
# so it sits above them and the experiment.
LAYERS = {
    "core": set(),
    "config.schema": {"core"},
    "config": {"core", "controllers", "experiment"},
    "controllers": {"core", "config.schema"},
    "criterion": {"core", "config", "controllers", "experiment"},
    "experiment": {"core", "config", "controllers"},
    "results": {"core", "config", "controllers", "experiment", "criterion"},
    "plots": {"core", "config", "controllers", "experiment", "criterion", "results"},
    "sweeps": {"core", "config", "controllers", "experiment", "criterion", "results", "plots"},
    "sessions": {"core", "config", "controllers", "experiment", "results", "plots"},
    "paper": {"core", "config", "controllers", "experiment", "criterion", "results", "plots"},
    "cli": set(),  # the top: anything
}


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        out[name.removesuffix(".__init__")] = path
    return out


def imports(path: Path) -> tuple[set[str], set[str]]:
    """(module-level imports, imports inside functions) of ilctrack modules, without the
    ones under ``if TYPE_CHECKING:``."""
    tree = ast.parse(path.read_text())
    top, lazy = set(), set()

    def visit(node, inside_function: bool, typing_only: bool):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.Import | ast.ImportFrom):
                if isinstance(child, ast.Import):
                    names = [alias.name for alias in child.names]
                else:
                    base = child.module or ""
                    names = [base] + [f"{base}.{alias.name}" for alias in child.names]
                for name in names:
                    if name.startswith("ilctrack"):
                        (lazy if inside_function else top).add(name)
            function = isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            visit(child, inside_function or function, typing_only)

    visit(tree, False, False)
    return top, lazy


def resolve(name: str, known: dict[str, Path]) -> str | None:
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def role(module: str) -> str | None:
    parts = module.split(".")
    if ".".join(parts[1:3]) in LAYERS:
        return ".".join(parts[1:3])
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] in LAYERS) else None


def test_the_folders_are_the_roles_and_no_module_sits_loose():
    loose = [m for m in modules() if m.count(".") == 1 and m.split(".")[1] not in LAYERS]
    assert sorted(loose) == ["ilctrack.__main__"]


def test_no_layer_imports_upward_at_module_level():
    known = modules()
    wrong = []
    for module, path in known.items():
        mine = role(module)
        if mine is None or mine == "cli":
            continue
        top, _ = imports(path)
        for name in top:
            target = resolve(name, known)
            theirs = role(target) if target else None
            if theirs is None or theirs == mine or theirs.split(".")[0] == mine:
                continue
            if theirs not in LAYERS[mine]:
                wrong.append(f"{module} -> {target}")
    assert wrong == []


def test_core_needs_no_pydantic_and_nothing_above_it():
    for module, path in modules().items():
        if role(module) != "core":
            continue
        text = path.read_text()
        assert "import pydantic" not in text and "from pydantic" not in text, module
        top, lazy = imports(path)
        above = [n for n in top | lazy if not n.startswith("ilctrack.core")]
        assert above == [], (module, above)


def test_no_import_circles():
    # module-level and lazy imports alike; only a lazy import of plotting may point back
    known = modules()
    graph = {}
    for module, path in known.items():
        top, lazy = imports(path)
        lazy = {n for n in lazy if not n.startswith(("ilctrack.plots", "ilctrack.sweeps.plots"))}
        graph[module] = {resolve(n, known) for n in top | lazy} - {None, module}
    # a package's __init__ importing its own modules is not a circle of parts
    for module in graph:
        graph[module] = {t for t in graph[module] if not module.startswith(t + ".")}
    state: dict[str, int] = {}
    cycle: list[str] = []

    def walk(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in graph.get(node, ()):
            if state.get(nxt) == 1:
                cycle.extend(stack[stack.index(nxt) :] + [nxt])
                return True
            if state.get(nxt) is None and walk(nxt, stack):
                return True
        stack.pop()
        state[node] = 2
        return False

    for module in graph:
        if state.get(module) is None and walk(module, []):
            break
    assert cycle == []


@pytest.mark.slow
def test_every_module_imports_cold_in_its_own_interpreter():
    failed = []
    for module in modules():
        done = subprocess.run(
            [sys.executable, "-c", f"import {module}"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if done.returncode != 0:
            failed.append(f"{module}: {done.stderr.strip().splitlines()[-1]}")
    assert failed == []


def test_importing_the_plant_loads_no_law_and_no_pydantic():
    code = (
        "import sys, ilctrack.experiment.plant; "
        "print(any(m.startswith('ilctrack.controllers') for m in sys.modules), "
        "'pydantic' in sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert done.stdout.split() == ["False", "False"]


# Modules that cost a second or more to import and that a command imports only where it
# uses them (issue 21): cvxpy (the reference solvers), scipy.signal and scipy.stats (which
# scipy.signal and cvxpy pull in), scipy.optimize, and pyplot (which chooses a backend).
HEAVY = ("cvxpy", "scipy.signal", "scipy.stats", "scipy.optimize", "matplotlib.pyplot")


def _modules_after_command(tmp_path, *args: str) -> set[str]:
    """The modules loaded by the end of ``ilctrack <args>``, run as a user runs it (its
    own interpreter), recorded at exit."""
    record = tmp_path / f"modules-{len(list(tmp_path.iterdir()))}.json"
    code = (
        "import atexit, json, sys\n"
        f"write = lambda: open({str(record)!r}, 'w').write(json.dumps(sorted(sys.modules)))\n"
        "atexit.register(write)\n"
        f"sys.argv = ['ilctrack', *{list(args)!r}]\n"
        "from ilctrack.cli.app import main\n"
        "main()\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    return set(json.loads(record.read_text()))


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))


# What checking an LTI config needs of scipy is scipy.linalg (the ZOH's expm); the rest,
# and the front ends of the solvers and of CasADi, only the laws' updates or a nonlinear
# model use (issue 21: scipy.sparse alone, through LinearOperator, cost 0.3 s).
NOT_FOR_VALIDATE = ("scipy.sparse", "casadi", "daqp", "piqp", "matplotlib")


def _loaded(modules: set[str], names: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if any(m == n or m.startswith(n + ".") for n in names))


def test_validate_loads_no_matplotlib_and_no_solver_front_end(tmp_path):
    loaded = _modules_after_command(tmp_path, "validate", "configs/ilc_qp.yaml", "-q")
    assert "ilctrack.config.experiment" in loaded  # it did validate
    assert _heavy(loaded) == []
    assert _loaded(loaded, NOT_FOR_VALIDATE) == []


@pytest.mark.slow
def test_validate_of_every_lti_law_loads_no_scipy_sparse_casadi_or_solver(tmp_path):
    """Every law on a plant not in the repo (3 states, 2 inputs, 2 outputs, random, its
    C B_d invertible), each config validated in its own interpreter; the laws themselves
    are all imported by the registry either way, so this holds their checks too."""
    import yaml

    rng = np.random.default_rng(2026)
    A = rng.normal(size=(3, 3)) * 0.3 - np.eye(3)
    B = rng.normal(size=(3, 2))
    C = rng.normal(size=(2, 3))
    plant = {"A": A.tolist(), "B": B.tolist(), "C": C.tolist()}
    base = yaml.safe_load((ROOT / "configs" / "ilc_qp.yaml").read_text())
    base["nominal"] = plant
    base["plant"] = {"A": A.tolist(), "B": (0.9 * B).tolist(), "C": C.tolist()}
    base["x0"] = [0.0, 0.0, 0.0]
    settings = {  # each law's required parameters
        "ilc_qp": [],
        "ilc_lqr": [],
        "ilc_pd": ["controller.kp=0.5", "controller.kd=2.0"],
        "ilc_gradient": [],
        "ilc_norm_optimal": [],
        "ilc_constrained": [],
        "mpc": [],
    }
    for kind, extra in settings.items():
        path = tmp_path / f"{kind}.yaml"
        path.write_text(yaml.safe_dump(base))
        args = ["validate", str(path), "-q", "--set", f"controller.kind={kind}"]
        for setting in extra:
            args += ["--set", setting]
        loaded = _modules_after_command(tmp_path, *args)
        assert "ilctrack.config.experiment" in loaded, kind
        assert _heavy(loaded) == [] and _loaded(loaded, NOT_FOR_VALIDATE) == [], kind


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ilc_qp", "ilc_lqr", "mpc", "dc"])
def test_run_of_a_paper_config_loads_no_cvxpy_scipy_signal_or_stats(tmp_path, kind):
    """ILC-MF is not among them: its experiment keeps cvxpy's collocation, the plan its
    published count was made from (ilctrack/paper/configs.py, COLLOCATION_SOLVER)."""
    args = ("run", f"configs/{kind}.yaml", "-q", "--results-dir", str(tmp_path / "results"))
    loaded = _modules_after_command(tmp_path, *args)
    assert "matplotlib.figure" in loaded  # it did draw its figures
    assert _heavy(loaded) == []
    # their laws use scipy.linalg's factorisations, not scipy.sparse, CasADi or PIQP
    assert _loaded(loaded, ("scipy.sparse", "casadi", "piqp")) == []
