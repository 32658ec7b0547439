"""The package's design holds: no import cycles, no private names across modules, and the
README's Python examples run as written."""

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "bevgs"
ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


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


@pytest.mark.slow
def test_no_import_cycles_between_files():
    assert _cycles(_graph()) == []


@pytest.mark.slow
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


@pytest.mark.slow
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


# ------------------------------------------------------------------ what each package may import

MAY_IMPORT = "May import:"
#: Longest module, in lines; a module of numba kernels (its docstring says so) may be longer.
MAX_MODULE_LINES = 500


def _packages() -> list[str]:
    """Every package under ``bevgs`` (``bevgs`` itself aside: its modules are not governed)."""
    return [m for m in MODULES if m != "bevgs" and _is_package(m)]


def parse_may_import(doc: str | None) -> list[str] | None:
    """The names of a package docstring's ``May import:`` line (``nothing``: none), or None
    where it has no such line. More than one such line is an error."""
    lines = [line.strip() for line in (doc or "").splitlines() if line.strip().startswith(MAY_IMPORT)]
    if not lines:
        return None
    assert len(lines) == 1, f"more than one '{MAY_IMPORT}' line: {lines}"
    names = [n.strip() for n in lines[0][len(MAY_IMPORT):].split(",") if n.strip()]
    return [] if names == ["nothing"] else names


def _may_import_lists() -> dict[str, list[str] | None]:
    """Package -> its ``May import:`` list (None without the line)."""
    return {p: parse_may_import(ast.get_docstring(ast.parse(MODULES[p].read_text()))) for p in _packages()}


def governing_package(module: str, lists: dict[str, list[str] | None], is_package) -> str | None:
    """The nearest package holding ``module`` (the package itself, for its ``__init__``) whose
    docstring has a ``May import:`` line; None for ``bevgs`` and its top-level modules."""
    parts = module.split(".")
    k = len(parts) if is_package(module) else len(parts) - 1
    for n in range(k, 1, -1):
        if lists.get(".".join(parts[:n])) is not None:
            return ".".join(parts[:n])
    return None


def import_allowed(target: str, package: str, names: list[str]) -> bool:
    """Whether a module governed by ``package`` may import ``target``: something of the package
    itself, or of a name on its list (a package: it and everything in it; ``bevgs``: the
    top-level package alone, e.g. its ``__version__``)."""
    for allowed in [package, *names]:
        if target == allowed or (allowed != "bevgs" and target.startswith(allowed + ".")):
            return True
    return False


def test_the_may_import_rule():
    lists = {"bevgs.data": ["bevgs.frames", "bevgs.validate"], "bevgs.data.synth": ["bevgs.data.rsrd"],
             "bevgs.data.loose": None}
    packages = {"bevgs", "bevgs.data", "bevgs.data.synth", "bevgs.data.loose"}
    gov = lambda m: governing_package(m, lists, packages.__contains__)  # noqa: E731
    assert gov("bevgs.data.pcd") == gov("bevgs.data") == gov("bevgs.data.loose.x") == "bevgs.data"
    assert gov("bevgs.data.synth.scene") == gov("bevgs.data.synth") == "bevgs.data.synth"
    assert gov("bevgs.frames") is None and gov("bevgs") is None
    assert import_allowed("bevgs.data.synth.scene", "bevgs.data", lists["bevgs.data"])  # its own package
    assert import_allowed("bevgs.validate", "bevgs.data", lists["bevgs.data"])
    assert not import_allowed("bevgs.model", "bevgs.data", lists["bevgs.data"])
    assert import_allowed("bevgs.data.rsrd", "bevgs.data.synth", lists["bevgs.data.synth"])
    assert not import_allowed("bevgs.data.pcd", "bevgs.data.synth", lists["bevgs.data.synth"])  # a submodule alone
    assert not import_allowed("bevgs.data", "bevgs.data.synth", lists["bevgs.data.synth"])
    assert import_allowed("bevgs", "bevgs.model", ["bevgs"]) and not import_allowed("bevgs.api", "bevgs.model", ["bevgs"])
    assert parse_may_import("Networks.\n\nMay import: bevgs.frames, bevgs.data.pcd\n") == ["bevgs.frames",
                                                                                            "bevgs.data.pcd"]
    assert parse_may_import("May import: nothing") == [] and parse_may_import("Networks.") is None


def test_every_package_says_what_it_may_import():
    """Every package's docstring says what the package holds and has one ``May import:`` line
    naming bevgs modules and packages that exist."""
    problems = []
    for package, names in _may_import_lists().items():
        doc = ast.get_docstring(ast.parse(MODULES[package].read_text()))
        where = MODULES[package].relative_to(ROOT)
        if names is None:
            problems.append(f"{package} ({where}): no '{MAY_IMPORT} bevgs.x, bevgs.y' line in its docstring")
            continue
        if not [line for line in doc.splitlines() if line.strip() and not line.strip().startswith(MAY_IMPORT)]:
            problems.append(f"{package} ({where}): its docstring does not say what the package holds")
        problems += [f"{package} ({where}): '{MAY_IMPORT}' names {n}, not a bevgs module or package"
                     for n in names if n not in MODULES]
    assert problems == [], "\n".join(problems)


def test_no_module_imports_outside_its_package_list():
    """A module of a package imports (at any depth, inside functions too) only its package and
    what the ``May import:`` line of its nearest package with one allows."""
    lists = _may_import_lists()
    problems = []
    for m in MODULES:
        package = governing_package(m, lists, _is_package)
        if package is None:
            continue
        for target, _, line in _imports(m):
            t = _existing(target) or target
            if not import_allowed(t, package, lists[package]):
                problems.append(f"{m}:{line} imports {t}, not on {package}'s '{MAY_IMPORT}' line")
    assert problems == [], "\n".join(problems)


def _holds_numba_kernels(path: Path) -> bool:
    return bool(re.search(r"\bnumba kernels?\b", ast.get_docstring(ast.parse(path.read_text())) or "", re.I))


def test_no_module_over_500_lines():
    long = [f"{m} ({path.relative_to(ROOT)}): {n} lines" for m, path in MODULES.items()
            if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES and not _holds_numba_kernels(path)]
    assert long == [], f"modules over {MAX_MODULE_LINES} lines (split them, or say in the docstring that it holds " \
                       f"numba kernels): " + "; ".join(long)


# ------------------------------------------------------------------ README


def python_blocks(text: str) -> list[str]:
    """The ```python blocks of a Markdown text."""
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def run_python_blocks(text: str, name: str, synth_root: Path, onnx_path: Path | None = None) -> int:
    """Run every ```python block of ``text`` (the page ``name``) in the current folder, each in
    a namespace of its own, with the placeholders a reader replaces pointed at files this test
    run has: the dataset roots at the session's synthetic dataset, ``road.jpg`` at one of its
    left images, ``examples/camera.yaml`` at the repository's camera file, ``model.onnx`` at
    the shipped model's ONNX export; long runs are cut short (60 refine iterations -> 2, the
    fly-forward video of ``rec.save`` -> 2 frames). ``elevation_cm``, ``sh``, ``cfg`` and
    ``camera`` are given (the rendering example's inputs). Returns the number of blocks run."""
    import torch

    from bevgs.config import get_preset
    from bevgs.frames import GEOMETRY_GRID
    from bevgs.render.testing import rsrd_camera

    root = str(synth_root)
    image = sorted(Path(root).glob("train/*/left_half/*.jpg"))[0]
    paths = {'"/data/RSRD-dense"': repr(root), '"/imgs"': repr(root), '"/calib"': repr(f"{root}/calib"),
             '"/index"': repr(f"{root}/filenames"), '"/gt"': repr(f"{root}/preprocessed"),
             '"road.jpg"': repr(str(image)), '"examples/camera.yaml"': repr(str(ROOT / "examples" / "camera.yaml")),
             "iterations=60": "iterations=2", 'rec.save("rec/")': 'rec.save("rec/", video_frames=2)'}
    if onnx_path is not None:
        paths['"model.onnx"'] = repr(str(onnx_path))
    cfg = get_preset("cpu")
    n = cfg.model.gaussian_grid_shape[0] * cfg.model.gaussian_grid_shape[1]
    blocks = python_blocks(text)
    for code in blocks:
        if '"model.onnx"' in code and onnx_path is None:
            raise AssertionError(f"{name}: an example reads model.onnx, and no ONNX file was given")
        for a, b in paths.items():
            code = code.replace(a, b)
        namespace = {"cfg": cfg, "elevation_cm": torch.zeros(GEOMETRY_GRID.shape), "sh": torch.zeros(n, 4, 3),
                     "camera": rsrd_camera(0.5)}
        exec(compile(code, name, "exec"), namespace)
    return len(blocks)


@pytest.mark.slow
def test_readme_python_examples_run(synth_root, shipped_onnx, tmp_path, monkeypatch):
    """Every ```python block of the README runs as written, the ONNX one included (see
    ``run_python_blocks`` for the placeholders it points at this run's files)."""
    text = README.read_text()
    assert len(python_blocks(text)) >= 4, "the README's Python examples were not found"
    commented = [line for code in python_blocks(text) for line in code.splitlines()
                 if re.match(r"\s*#\s*[A-Za-z_][\w.\[\]\"']*\s*(=|\()", line)]
    assert commented == [], f"commented-out code in the README's Python examples: {commented}"
    monkeypatch.chdir(tmp_path)
    run_python_blocks(text, "README.md", synth_root, onnx_path=shipped_onnx[0])
    assert (tmp_path / "rec" / "summary.json").is_file()
    assert (tmp_path / "data" / "synth" / "synth.json").is_file()


@pytest.mark.parametrize("path", ["bevgs.config.DataConfig", "bevgs.data.RSRDDataset", "bevgs.data.RSRDLayout",
                                  "bevgs.render.GridGaussians", "bevgs.render.rasterize", "bevgs.render.save_ply",
                                  "bevgs.render.load_ply", "bevgs.infer.refine.refine",
                                  "bevgs.infer.refine.refine_sample", "bevgs.model.load_model",
                                  "bevgs.frames.GEOMETRY_GRID", "bevgs.frames.StereoCamera"])
def test_public_names_the_readme_shows_are_importable(path):
    import importlib

    module, name = path.rsplit(".", 1)
    assert hasattr(importlib.import_module(module), name)
