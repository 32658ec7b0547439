"""The documentation holds together: every relative link reaches a file (and a heading, where it
names one), the generated parts of docs/cli.md and docs/results.md are up to date with the
parser and results/, and the docs' Python examples run."""

import importlib.util
import json
import re
from pathlib import Path

import pytest

from test_structure import python_blocks, run_python_blocks

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: The pages whose links are checked: the README, every docs page and the other Markdown files
#: at the repository's top level and in results/ and studies/.
PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "results" / "README.md",
                ROOT / "studies" / "README.md", *DOCS.glob("*.md")])
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, DOCS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _prose(text: str) -> str:
    """``text`` without its fenced code blocks (their brackets are not links)."""
    return re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)


def _anchors(text: str) -> set[str]:
    """The anchors GitHub gives the headings of a Markdown text."""
    out, seen = set(), {}
    for line in _prose(text).splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m[1].strip().lower().replace("`", "")).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_the_anchor_rule_is_githubs():
    text = "# Results at a glance\n## `bevgs eval`\n## The track plane's sd, and a spread\n## Speed\n## Speed\n"
    assert _anchors(text) == {"results-at-a-glance", "bevgs-eval", "the-track-planes-sd-and-a-spread", "speed",
                              "speed-1"}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_to_an_existing_file(page):
    text = page.read_text()
    broken = []
    for target in LINK.findall(_prose(text)):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest.read_text()):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert broken == [], f"{page.name}: {broken}"


def test_no_page_names_a_run_folder_without_the_command_that_makes_it():
    """A page that names a local run folder (``runs/NAME``) holds the command that writes it
    (``--out runs/NAME``), or links the table of runs in docs/results.md, which holds it."""
    runs = (DOCS / "results.md").read_text()
    problems = []
    for page in PAGES:
        text = re.sub(r"<!-- help:.*?<!-- /help -->", "", page.read_text(), flags=re.S)  # the commands' own help
        for name in sorted(set(re.findall(r"runs/[\w.-]+", text))):
            here = f"--out {name}" in text
            listed = f"--out {name}" in runs and ("results.md#the-runs" in text or page.name == "results.md")
            if not (here or listed):
                problems.append(f"{page.name}: {name}")
    assert problems == [], f"run folders named without the command that makes them: {problems}"


def test_the_results_page_is_built_from_results():
    make = _script("make_results")
    page = (DOCS / "results.md").read_text()
    assert make.render(page) == page, "docs/results.md is out of date: run python docs/make_results.py"


def test_the_results_builder_renders_a_record(tmp_path):
    make = _script("make_results")
    doc = {"name": "render", "command": "python bench/render.py --presets cpu", "commit": "0123456789abcdef",
           "uncommitted_changes": False, "date": "2026-01-01T00:00:00+00:00", "cpu": "CPU X", "cores": 2,
           "cores_usable": 2, "load_average": [0.5, 0.4, 0.3], "environment": {"OMP_WAIT_POLICY": "passive"},
           "versions": {"bevgs": "0.1.0", "torch": "2.0", "numpy": "2.0", "python": "3.11"},
           "figures": {"presets": {"cpu": {"forward_s": 0.0241, "backends": ["cpu", "torch"]}}, "rows": [{"a": 1}]}}
    (tmp_path / "render.json").write_text(json.dumps(doc))
    text = make.build(tmp_path)
    assert text.startswith(make.BEGIN) and text.endswith(make.END)
    assert "python bench/render.py --presets cpu" in text and "Commit 0123456789" in text
    assert "| `presets.cpu.forward_s` | 0.0241 |" in text and "| `rows.0.a` | 1 |" in text
    page = f"# R\n\nhand-kept\n\n{make.BEGIN}\nold\n{make.END}\n\nmore hand-kept\n"
    assert make.render(page, tmp_path) == f"# R\n\nhand-kept\n\n{text}\n\nmore hand-kept\n"
    with pytest.raises(ValueError, match="one"):
        make.render("no markers", tmp_path)


def test_every_command_and_option_is_in_the_cli_page():
    make = _script("make_cli")
    page = (DOCS / "cli.md").read_text()
    blocks = {m["name"]: m for m in make.BLOCK.finditer(page)}
    parsers = make.commands()
    assert sorted(set(parsers) - set(blocks)) == [], "commands without a block in docs/cli.md"
    assert sorted(set(blocks) - set(parsers)) == [], "blocks in docs/cli.md for no command"
    for name, m in blocks.items():
        if m["same"]:
            assert make.options(parsers[name]) == make.options(parsers[m["same"]]), \
                f"bevgs {name} no longer takes the options of bevgs {m['same']}"
            continue
        usage = m["body"].split("\n\n")[0]  # the usage lines name exactly the command's options
        listed = set(re.findall(r"(?<![\w-])(--?[a-z][\w-]*)", usage.split(f"bevgs {name}".strip(), 1)[-1]))
        actions = [a.option_strings for a in parsers[name]._actions if a.option_strings]
        stale = sorted(listed - make.options(parsers[name]))
        missing = sorted(strings[-1] for strings in actions if not listed & set(strings))
        assert (stale, missing) == ([], []), \
            f"bevgs {name}: docs/cli.md is out of date (run python docs/make_cli.py): no longer {stale}, missing {missing}"


@pytest.mark.slow
def test_the_docs_python_examples_run(synth_root, shipped_onnx, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ran = 0
    for page in sorted(DOCS.glob("*.md")):
        if python_blocks(page.read_text()):
            ran += run_python_blocks(page.read_text(), f"docs/{page.name}", synth_root, onnx_path=shipped_onnx[0])
    assert ran >= 4
    assert (tmp_path / "road.ply").is_file()


def test_the_files_the_code_names_exist():
    """Docstrings, messages, tests and pages that name a page or script (``docs/...``,
    ``bench/...``, ``studies/...``) name one that exists: moving a file means fixing what
    points to it."""
    named = set()
    for path in [*(ROOT / "src").rglob("*.py"), *(ROOT / "tests").glob("*.py"), *(ROOT / "bench").glob("*.py"),
                 *(ROOT / "studies").glob("*.py"), *DOCS.glob("*.py"), *PAGES]:
        named.update(re.findall(r"\b((?:docs|bench|studies)/[\w./-]+\.(?:md|py|png))", path.read_text()))
    assert sorted(p for p in named if not (ROOT / p).is_file()) == []


def test_record_writes_the_figures_with_their_conditions(tmp_path, monkeypatch):
    """``bench/_record.py``: results/<name>.json holds the figures, the command and what they
    were measured with, and the results page's builder reads it."""
    import numpy as np

    spec = importlib.util.spec_from_file_location("_record", ROOT / "bench" / "_record.py")
    rec = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rec)
    monkeypatch.setattr(rec, "RESULTS", tmp_path)
    path = rec.record("render", {"fps": np.float32(2.5), "sizes": np.arange(3)}, "python bench/render.py")
    doc = json.loads(path.read_text())
    assert path == tmp_path / "render.json" and not list(tmp_path.glob(".*"))
    assert doc["figures"] == {"fps": 2.5, "sizes": [0, 1, 2]} and doc["command"] == "python bench/render.py"
    assert len(doc["commit"]) == 40 and set(doc["versions"]) == {"python", "torch", "numpy", "bevgs"}
    assert doc["cores"] >= 1 and len(doc["load_average"]) == 3 and doc["cpu"]
    with pytest.raises(ValueError, match="letters"):
        rec.record("../x", {}, "c")
    assert "| `fps` | 2.5 |" in _script("make_results").build(tmp_path)
