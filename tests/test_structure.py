"""The package's design holds: no import cycles, no private names across modules, and the
README's Python examples run as written."""

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "bevgs"
README = Path(__file__).resolve().parents[1] / "README.md"


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package."""
    out = {}
    for path in sorted(SRC.rglob("*.py")):
        parts = ("bevgs",) + path.relative_to(SRC).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _existing(name: str) -> str | None:
    """The longest prefix of ``name`` that is a bevgs module (``bevgs.model.load_model`` -> ``bevgs.model``)."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in MODULES:
            return cand
    return None


def _imports(name: str) -> list[tuple[str, list[str], int]]:
    """(target module, imported names, line) of every import in module ``name``, at any depth
    (inside functions too), with relative imports resolved."""
    tree = ast.parse(MODULES[name].read_text())
    package = name if _is_package(name) else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "bevgs":
                    found.append((alias.name, [], node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "bevgs":
                continue
            names = [a.name for a in node.names]
            # "from . import outputs": the names are modules
            subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
            if subs:
                found += [(s, [], node.lineno) for s in subs]
                names = [n for n in names if f"{target}.{n}" not in MODULES]
                if not names:
                    continue
            found.append((target, names, node.lineno))
    return found


def _graph() -> dict[str, set[str]]:
    g = {m: set() for m in MODULES}
    for m in MODULES:
        for target, _, _ in _imports(m):
            t = _existing(target)
            if t is not None and t != m:
                g[m].add(t)
    return g


def _unit(module: str) -> str:
    """The sub-package a module belongs to (a top-level module is its own unit)."""
    parts = module.split(".")
    if len(parts) == 1:
        return module
    if len(parts) == 2 and not _is_package(module):
        return module
    return ".".join(parts[:2])


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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


def test_the_import_graph_walker_sees_imports_inside_functions():
    # bevgs.commands.eval imports the evaluation only when it runs
    targets = {t for t, _, _ in _imports("bevgs.commands.eval")}
    assert "bevgs.eval" in targets and "bevgs.model.loading" in targets
    assert "bevgs.infer.outputs" in {t for t, _, _ in _imports("bevgs.infer.reconstruct")}  # "from . import outputs"
    assert _unit("bevgs.eval.full") == "bevgs.eval" and _unit("bevgs.config") == "bevgs.config"
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_between_files():
    assert _cycles(_graph()) == []


def test_no_import_cycles_between_sub_packages():
    units = {}
    for m, targets in _graph().items():
        units.setdefault(_unit(m), set()).update(_unit(t) for t in targets if _unit(t) != _unit(m))
    assert _cycles(units) == [], "sub-packages import each other"


def _private_definitions() -> dict[str, set[str]]:
    """Private (single underscore) names defined in each module: functions, classes,
    methods, module-level assignments."""
    out = {}
    for m, path in MODULES.items():
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.Assign):
                names.update(t.id for t in node.targets if isinstance(t, ast.Name))
        out[m] = {n for n in names if n.startswith("_") and not n.startswith("__")}
    return out


def test_no_private_names_used_across_modules():
    private = _private_definitions()
    problems = []
    for m, path in MODULES.items():
        for target, names, line in _imports(m):
            for n in names:
                if n.startswith("_") and not n.startswith("__"):
                    problems.append(f"{m}:{line} imports {n} from {target}")
        own = private[m]
        elsewhere = set().union(*(v for k, v in private.items() if k != m)) - own
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr in elsewhere:
                base = node.value
                if not (isinstance(base, ast.Name) and base.id in ("self", "cls")):
                    problems.append(f"{m}:{node.lineno} uses .{node.attr}, private to another module")
    assert problems == []


# ------------------------------------------------------------------ README


def _readme_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_python_examples_run(synth_root, tmp_path, monkeypatch):
    """Every ```python block of the README runs, with its placeholder dataset paths pointed
    at a synthetic dataset and ``elevation_cm``, ``sh``, ``cfg``, ``camera`` given."""
    import torch

    from bevgs.config import get_preset
    from bevgs.frames import GEOMETRY_GRID
    from bevgs.render.testing import rsrd_camera

    blocks = _readme_blocks()
    assert len(blocks) >= 3, "the README's Python examples were not found"
    root = str(synth_root)
    paths = {'"/data/RSRD-dense"': repr(root), '"/imgs"': repr(root), '"/calib"': repr(f"{root}/calib"),
             '"/index"': repr(f"{root}/filenames"), '"/gt"': repr(f"{root}/preprocessed"),
             "iterations=60": "iterations=2"}
    cfg = get_preset("cpu")
    n = cfg.model.gaussian_grid_shape[0] * cfg.model.gaussian_grid_shape[1]
    monkeypatch.chdir(tmp_path)
    for code in blocks:
        for a, b in paths.items():
            code = code.replace(a, b)
        namespace = {"cfg": cfg, "elevation_cm": torch.zeros(GEOMETRY_GRID.shape), "sh": torch.zeros(n, 4, 3),
                     "camera": rsrd_camera(0.5)}
        exec(compile(code, "README.md", "exec"), namespace)
    assert (tmp_path / "road.ply").is_file()


@pytest.mark.parametrize("path", ["bevgs.config.DataConfig", "bevgs.data.RSRDDataset", "bevgs.data.RSRDLayout",
                                  "bevgs.render.GridGaussians", "bevgs.render.rasterize", "bevgs.render.save_ply",
                                  "bevgs.render.load_ply", "bevgs.infer.refine.refine",
                                  "bevgs.infer.refine.refine_sample", "bevgs.model.load_model",
                                  "bevgs.frames.GEOMETRY_GRID", "bevgs.frames.StereoCamera"])
def test_public_names_the_readme_shows_are_importable(path):
    import importlib

    module, name = path.rsplit(".", 1)
    assert hasattr(importlib.import_module(module), name)
