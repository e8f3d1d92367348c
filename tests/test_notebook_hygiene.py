"""Hygiene of the stored notebooks (CONVENTIONS §3): what nbval cannot check by running them.

``pytest --nbval`` runs the notebooks and compares their stored outputs. It cannot tell whether they
are stored the way the conventions ask: kernel ``python3``, executed top to bottom in one fresh kernel,
nbval markers that actually apply, nothing installed or downloaded, PNG figures only, no progress bars
or live plots, and the teaching skeleton. :func:`notebook_problems` lists every violation in a
notebook. The tests run it on every ``notebooks/NN_*.ipynb`` and check that it catches bad notebooks
built in ``tmp_path``.
"""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parents[1] / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("[0-9][0-9]_*.ipynb"))

# Markers nbval reads from comment lines (nbval/plugin.py ``comment_markers``). NBVAL_SKIP is banned:
# a skipped cell defines nothing, so later cells fail or silently test less.
ALLOWED_MARKERS = {"NBVAL_IGNORE_OUTPUT", "NBVAL_CHECK_OUTPUT", "NBVAL_RAISES_EXCEPTION"}
MARKER_LINE = re.compile(r"^# (NBVAL_[A-Z_]+)\s*$")
ANY_MARKER = re.compile(r"NBVAL_\w*|PYTEST_VALIDATE_\w*")
BANNED_TAGS = {"nbval-skip"}
RAISES_TAGS = {"raises-exception", "nbval-raises-exception"}

SHELL_LINE = re.compile(r"^\s*(!|%{1,2}(pip|conda|mamba|bash|sh|system|sx|script)\b)")
INSTALL = re.compile(r"\b(pip|conda|mamba|apt(-get)?)\s+install\b")
DOWNLOAD = re.compile(r"\b(urllib|requests|wget|curl|urlretrieve|torch\.hub|load_state_dict_from_url|"
                      r"hf_hub_download|snapshot_download|download_url)\b")
SVG_SOURCE = re.compile(r"(set_matplotlib_formats|figure_format)[^\n]*svg", re.IGNORECASE)
TQDM_TEXT = re.compile(r"\d+%\|[^|\n]*\||\d+(\.\d+)?\s*it/s\]|[█▏▎▍▌▋▊▉]{3}")
H1 = re.compile(r"^#\s+\S")


def _source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def _text(value) -> str:
    return "".join(value) if isinstance(value, list) else str(value)


def _heading(cells: list[dict], title: str) -> bool:
    pat = re.compile(rf"^#{{1,6}}\s+(\d+\.?\s*)?{title}\b", re.MULTILINE | re.IGNORECASE)
    return any(c["cell_type"] == "markdown" and pat.search(_source(c)) for c in cells)


def _marker_problems(where: str, src: str) -> list[str]:
    """Markers must be whole ``# NBVAL_...`` comment lines at the top of the cell, from the allowed set."""
    problems, lines = [], src.splitlines()
    n_lead = 0
    while n_lead < len(lines) and MARKER_LINE.match(lines[n_lead]):
        name = MARKER_LINE.match(lines[n_lead]).group(1)
        if name == "NBVAL_SKIP":
            problems.append(f"{where}: NBVAL_SKIP is not allowed (a skipped cell defines nothing for later cells)")
        elif name not in ALLOWED_MARKERS:
            problems.append(f"{where}: unknown nbval marker {name!r} (allowed: {sorted(ALLOWED_MARKERS)})")
        n_lead += 1
    for k, line in enumerate(lines[n_lead:], start=n_lead + 1):
        if ANY_MARKER.search(line):
            problems.append(f"{where}, line {k}: nbval marker not as a '# NBVAL_...' line at the start of the cell: "
                            f"{line.strip()!r}")
    return problems


def _output_problems(where: str, outputs: list[dict]) -> list[str]:
    problems = []
    for out in outputs:
        data = out.get("data", {})
        if "image/svg+xml" in data:
            problems.append(f"{where}: SVG figure output (use PNG; nbval compares SVG text)")
        if "application/vnd.jupyter.widget-view+json" in data:
            problems.append(f"{where}: widget output (e.g. a tqdm.notebook bar)")
        texts = [_text(out.get("text", ""))] + [_text(data[k]) for k in ("text/plain", "text/html") if k in data]
        if any(TQDM_TEXT.search(t) for t in texts):
            problems.append(f"{where}: progress bar in the outputs (tqdm must be off in notebooks)")
    return problems


def notebook_problems(path: Path) -> list[str]:
    """Every violation of the notebook conventions in the stored notebook at ``path`` (empty if clean)."""
    import nbformat

    try:
        nb = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        return [f"cannot read {path} as JSON: {e}"]
    problems = []
    try:
        nbformat.validate(nbformat.from_dict(copy.deepcopy(nb)))
    except nbformat.ValidationError as e:
        problems.append(f"not a valid nbformat notebook: {e.message}")
    kernel = nb.get("metadata", {}).get("kernelspec", {}).get("name")
    if kernel != "python3":
        problems.append(f"kernelspec name: expected 'python3', got {kernel!r}")
    cells = nb.get("cells", [])

    if not cells or cells[0]["cell_type"] != "markdown" or not H1.match(_source(cells[0]).lstrip()):
        problems.append("the first cell must be a markdown cell starting with an H1 title ('# ...')")
    for title in ("Summary", "Exercises"):
        if not _heading(cells, title):
            problems.append(f"no markdown heading {title!r}")

    code_cells = [(i, c) for i, c in enumerate(cells) if c["cell_type"] == "code" and _source(c).strip()]
    if not code_cells or "sd.nb.setup(" not in _source(code_cells[0][1]):
        problems.append("the first code cell must call sd.nb.setup(...)")

    expected_count = 1
    has_png = False
    for i, cell in enumerate(cells):
        where, src = f"cell {i}", _source(cell)
        if cell["cell_type"] != "code":
            if ANY_MARKER.search(src):
                problems.append(f"{where}: nbval marker in a {cell['cell_type']} cell (nbval only reads code cells)")
            continue
        outputs = cell.get("outputs", [])
        if not src.strip():
            if outputs:
                problems.append(f"{where}: empty code cell with outputs")
            continue
        count = cell.get("execution_count")
        if count != expected_count:
            problems.append(f"{where}: execution_count {count!r}, expected {expected_count} "
                            "(store notebooks executed top to bottom in one fresh kernel: make notebooks)")
        expected_count = (count if isinstance(count, int) else expected_count) + 1

        problems += _marker_problems(where, src)
        tags = set(cell.get("metadata", {}).get("tags", []))
        for tag in sorted(tags & BANNED_TAGS):
            problems.append(f"{where}: cell tag {tag!r} is not allowed")
        for k, line in enumerate(src.splitlines(), start=1):
            if SHELL_LINE.match(line):
                problems.append(f"{where}, line {k}: shell or install magic {line.strip()!r}")
        if INSTALL.search(src):
            problems.append(f"{where}: installs packages (notebooks never install anything)")
        if DOWNLOAD.search(src):
            problems.append(f"{where}: downloads ({DOWNLOAD.search(src).group(0)!r}); notebooks never download")
        if "clear_output" in src:
            problems.append(f"{where}: clear_output (live plots accumulate outputs under nbval)")
        if SVG_SOURCE.search(src):
            problems.append(f"{where}: switches figures to SVG")

        problems += _output_problems(where, outputs)
        has_png |= any("image/png" in o.get("data", {}) for o in outputs)
        raises = bool(tags & RAISES_TAGS) or "NBVAL_RAISES_EXCEPTION" in src
        errored = any(o.get("output_type") == "error" for o in outputs)
        if errored and not raises:
            problems.append(f"{where}: stored error output in a cell not tagged 'raises-exception'")
        if raises and not errored:
            problems.append(f"{where}: tagged to raise but its stored outputs hold no error")
    if not has_png:
        problems.append("no stored PNG figure (image/png output) anywhere")
    return problems


# ----------------------------------------------------------------------------- the real notebooks


def test_notebooks_exist():
    assert NOTEBOOKS, f"no notebooks matching NN_*.ipynb in {NOTEBOOK_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_hygiene(path: Path):
    problems = notebook_problems(path)
    assert not problems, f"{path.name}:\n  " + "\n  ".join(problems)


# ----------------------------------------------------------------------------- the checker itself


def _md(text: str) -> dict:
    return {"cell_type": "markdown", "metadata": {}, "source": text}


def _code(src: str, count: int | None, outputs: list | None = None, tags: list | None = None) -> dict:
    meta = {"tags": tags} if tags else {}
    return {"cell_type": "code", "execution_count": count, "metadata": meta, "outputs": outputs or [], "source": src}


def _stream(text: str) -> dict:
    return {"output_type": "stream", "name": "stdout", "text": text}


def _png(count: int) -> dict:
    return {"output_type": "execute_result", "execution_count": count, "metadata": {},
            "data": {"image/png": "iVBORw0KGgo=", "text/plain": "<Figure size 640x480 with 1 Axes>"}}


def _error() -> dict:
    return {"output_type": "error", "ename": "ValueError", "evalue": "n: bad", "traceback": []}


def good_notebook() -> dict:
    """A minimal notebook that follows every rule."""
    cells = [
        _md("# A title\n\n> one-line aim"),
        _code("import selfdeco_lite as sd\nsd.nb.setup(seed=0)", 1),
        _md("## 1. An idea\n\n$$x = y$$"),
        _code("x = 1\nprint(x)", 2, [_stream("1\n")]),
        _code("# NBVAL_IGNORE_OUTPUT\nprint('timing 0.123 s')", 3, [_stream("timing 0.123 s\n")]),
        _code("fig", 4, [_png(4)]),
        _code("raise ValueError('n: bad')", 5, [_error()], tags=["raises-exception"]),
        _code("", None),
        _md("## Summary\n\n- done"),
        _md("## Exercises\n\n1. more"),
        _md("## References\n\n- a paper"),
    ]
    return {"cells": cells, "nbformat": 4, "nbformat_minor": 4,
            "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                         "language_info": {"name": "python"}}}


def _write(tmp_path: Path, nb: dict) -> Path:
    path = tmp_path / "99_bad.ipynb"
    path.write_text(json.dumps(nb), encoding="utf-8")
    return path


def test_checker_accepts_a_good_notebook(tmp_path):
    assert notebook_problems(_write(tmp_path, good_notebook())) == []


def _set(cell: int, **fields):
    def mutate(nb):
        nb["cells"][cell].update(fields)
    return mutate


def _append_line(cell: int, line: str):
    def mutate(nb):
        nb["cells"][cell]["source"] += "\n" + line
    return mutate


def _kernel(nb):
    nb["metadata"]["kernelspec"]["name"] = "conda-env-selfdeco-py"


def _swap_counts(nb):
    nb["cells"][3]["execution_count"], nb["cells"][4]["execution_count"] = 3, 2


def _drop_png(nb):
    nb["cells"][5]["outputs"] = [_stream("done\n")]


def _svg(nb):
    nb["cells"][5]["outputs"][0]["data"]["image/svg+xml"] = "<svg></svg>"


def _no_summary(nb):
    nb["cells"][8]["source"] = "## Wrap-up"


def _title_not_first(nb):
    nb["cells"].insert(0, _md("Some intro text without a title"))


def _setup_missing(nb):
    nb["cells"][1]["source"] = "import selfdeco_lite as sd"


def _untagged_error(nb):
    nb["cells"][6]["metadata"] = {}


BAD = {
    "kernelspec": (_kernel, "kernelspec name"),
    "unexecuted cell": (_set(3, execution_count=None), "execution_count None"),
    "out of order": (_swap_counts, "execution_count 3, expected 2"),
    "marker in markdown": (_set(2, source="## Idea\n# NBVAL_IGNORE_OUTPUT"), "marker in a markdown cell"),
    "marker after code": (_set(3, source="print(1)  # NBVAL_IGNORE_OUTPUT"), "not as a '# NBVAL_...' line"),
    "marker mid-cell": (_set(3, source="x = 1\n# NBVAL_IGNORE_OUTPUT\nprint(x)"), "not as a '# NBVAL_...' line"),
    "NBVAL_SKIP": (_set(3, source="# NBVAL_SKIP\nx = 1"), "NBVAL_SKIP is not allowed"),
    "misspelt marker": (_set(4, source="# NBVAL_IGNORE_OUTPTU\nprint(1)"), "unknown nbval marker"),
    "skip tag": (_set(3, metadata={"tags": ["nbval-skip"]}), "cell tag 'nbval-skip'"),
    "shell cell": (_append_line(3, "!ls data"), "shell or install magic"),
    "pip magic": (_append_line(3, "%pip install kornia"), "shell or install magic"),
    "pip install": (_append_line(3, "import subprocess; subprocess.run('pip install kornia', shell=True)"),
                    "installs packages"),
    "urllib": (_append_line(3, "import urllib.request"), "downloads"),
    "requests": (_append_line(3, "import requests"), "downloads"),
    "wget": (_append_line(3, "wget.download(url)"), "downloads"),
    "clear_output": (_append_line(3, "from IPython.display import clear_output"), "clear_output"),
    "svg backend": (_append_line(3, "%config InlineBackend.figure_format = 'svg'"), "switches figures to SVG"),
    "svg output": (_svg, "SVG figure output"),
    "tqdm bar": (_set(3, outputs=[_stream(" 40%|████      | 4/10 [00:01<00:01,  3.99it/s]\n")]), "progress bar"),
    "no png": (_drop_png, "no stored PNG figure"),
    "no summary": (_no_summary, "no markdown heading 'Summary'"),
    "no exercises": (_set(9, source="## Homework"), "no markdown heading 'Exercises'"),
    "no title": (_title_not_first, "H1 title"),
    "no setup": (_setup_missing, "sd.nb.setup"),
    "untagged error": (_untagged_error, "not tagged 'raises-exception'"),
    "stale raises tag": (_set(6, outputs=[]), "hold no error"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_checker_flags_bad_notebook(tmp_path, case):
    mutate, expected = BAD[case]
    nb = good_notebook()
    mutate(nb)
    problems = notebook_problems(_write(tmp_path, nb))
    assert any(expected in p for p in problems), f"{case}: expected a problem containing {expected!r}, got {problems}"


def test_checker_reports_unreadable_file(tmp_path):
    path = tmp_path / "01_broken.ipynb"
    path.write_text("{not json", encoding="utf-8")
    assert notebook_problems(path) and "cannot read" in notebook_problems(path)[0]
