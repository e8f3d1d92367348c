"""The repository's tools: ``tools/run_notebooks.py`` (``make notebooks``) and the Makefile's ``lab`` target.

The run-time bookkeeping is tested on tiny notebooks and a tiny README built in ``tmp_path``; one test
executes a one-cell notebook for real. The real notebooks are never executed here.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_tool():
    spec = importlib.util.spec_from_file_location("run_notebooks", ROOT / "tools" / "run_notebooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


rn = _load_tool()

README = """# project

| # | notebook | module(s) |
|---|---|---|
| 01 | `01_alpha` | `geometry` |

## Notebooks

| # | notebook | topic | run time (2 CPU cores) |
|---|---|---|---|
| 01 | [01_alpha](notebooks/01_alpha.ipynb) | first | ~11 s |
| 02 | [02_beta](notebooks/02_beta.ipynb) | second | ~25 s (after 01) |
| 03 | [03_gamma](notebooks/03_gamma.ipynb) | third |  |

Text after the table mentions 01_alpha again.
"""


def _notebook(header: str = "# 01 · Alpha\n\n> aim", code: str = "print(1 + 1)") -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_markdown_cell(header), nbformat.v4.new_code_cell(code)]
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    return nb


# ----------------------------------------------------------------------------- the header line


def test_runtime_line_has_the_documented_form():
    line = rn.runtime_line(22.6, cores=2)
    assert line == "*Run time: 23 s on 2 CPU cores, measured by `make notebooks`.*"
    assert rn.RUNTIME_LINE.fullmatch(line)
    assert rn.runtime_line(0.2, cores=1) == "*Run time: 1 s on 1 CPU core, measured by `make notebooks`.*"
    assert f"on {os.cpu_count()} CPU" in rn.runtime_line(5.0)


def test_set_runtime_line_appends_once_then_replaces():
    src = "# Title\n\n**Time.** About an hour to read."
    once = rn.set_runtime_line(src, rn.runtime_line(10, 2))
    assert once == src + "\n\n*Run time: 10 s on 2 CPU cores, measured by `make notebooks`.*"
    twice = rn.set_runtime_line(once, rn.runtime_line(42, 4))
    assert twice == src + "\n\n*Run time: 42 s on 4 CPU cores, measured by `make notebooks`.*"
    assert rn.set_runtime_line(twice, rn.runtime_line(42, 4)) == twice  # idempotent


def test_set_runtime_line_keeps_its_place_and_removes_duplicates():
    old = rn.runtime_line(7, 2)
    src = f"# Title\n\n{old}\n\nMore text.\n\n{old}\n\nEnd."
    out = rn.set_runtime_line(src, rn.runtime_line(9, 2))
    assert out == f"# Title\n\n{rn.runtime_line(9, 2)}\n\nMore text.\n\nEnd."
    assert len(rn.RUNTIME_LINE.findall(out)) == 1


def test_set_runtime_line_rejects_a_line_of_another_form():
    with pytest.raises(ValueError, match="run-time line"):
        rn.set_runtime_line("# T", "Run time: 5 s")


def test_set_notebook_runtime_writes_the_first_markdown_cell():
    nb = _notebook()
    nb.cells.insert(0, nbformat.v4.new_code_cell("x = 1"))  # the first *markdown* cell is the header
    rn.set_notebook_runtime(nb, 3.4, cores=2)
    assert nb.cells[1].source.endswith("\n\n*Run time: 3 s on 2 CPU cores, measured by `make notebooks`.*")
    assert nb.cells[0].source == "x = 1"
    no_markdown = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("x = 1")])
    with pytest.raises(ValueError, match="markdown"):
        rn.set_notebook_runtime(no_markdown, 3.4)


# ----------------------------------------------------------------------------- the README table


def _row(text: str, stem: str) -> str:
    table = text.split("## Notebooks")[1]
    return next(line for line in table.splitlines() if f"[{stem}]" in line)


def test_readme_cell_of_the_right_row_is_replaced():
    out = rn.set_readme_runtime(README, "01_alpha", 12.6, cores=2)
    assert _row(out, "01_alpha") == "| 01 | [01_alpha](notebooks/01_alpha.ipynb) | first | ~13 s |"
    changed = [(a, b) for a, b in zip(README.splitlines(), out.splitlines()) if a != b]
    assert len(changed) == 1 and len(out.splitlines()) == len(README.splitlines())  # nothing else moved
    assert "| 01 | `01_alpha` | `geometry` |" in out  # the other table that names it is untouched


def test_readme_note_after_the_value_is_kept_and_an_empty_cell_is_filled():
    out = rn.set_readme_runtime(README, "02_beta", 31.2, cores=2)
    assert _row(out, "02_beta").endswith("| ~31 s (after 01) |")
    out = rn.set_readme_runtime(out, "03_gamma", 4.0, cores=2)
    assert _row(out, "03_gamma").endswith("| third | ~4 s |")


def test_readme_header_gets_the_core_count():
    out = rn.set_readme_runtime(README, "01_alpha", 12.0, cores=8)
    assert "| # | notebook | topic | run time (8 CPU cores) |" in out
    assert "run time (1 CPU core)" in rn.set_readme_runtime(README, "01_alpha", 12.0, cores=1)


def test_readme_missing_row_is_an_error_not_a_skip():
    with pytest.raises(ValueError, match="04_delta"):
        rn.set_readme_runtime(README, "04_delta", 5.0, cores=2)
    with pytest.raises(ValueError, match="04_delta"):
        rn.check_readme_rows(README, ["01_alpha", "04_delta"])
    rn.check_readme_rows(README, ["01_alpha", "02_beta", "03_gamma"])


def test_readme_without_or_with_two_runtime_tables_is_an_error():
    with pytest.raises(ValueError, match="exactly one table"):
        rn.set_readme_runtime(README.replace("run time (2 CPU cores)", "time"), "01_alpha", 5.0)
    with pytest.raises(ValueError, match="exactly one table"):
        rn.check_readme_rows(README + "\n| a | run time (2 CPU cores) |\n|---|---|\n", ["01_alpha"])


def test_readme_crlf_line_endings_survive():
    crlf = README.replace("\n", "\r\n")
    out = rn.set_readme_runtime(crlf, "01_alpha", 12.6, cores=2)
    assert out.count("\r\n") == crlf.count("\r\n") and "| ~13 s |\r\n" in out


def test_write_atomic_replaces_the_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "README.md"
    path.write_text("old", encoding="utf-8")
    rn.write_atomic(path, "new")
    assert path.read_text(encoding="utf-8") == "new" and sorted(tmp_path.iterdir()) == [path]

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(rn.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        rn.write_atomic(path, "newer")
    assert path.read_text(encoding="utf-8") == "new" and sorted(tmp_path.iterdir()) == [path]


def test_main_checks_every_row_before_running_anything(tmp_path, monkeypatch):
    readme = tmp_path / "README.md"
    readme.write_text(README, encoding="utf-8")
    paths = []
    for stem in ("01_alpha", "04_delta"):
        paths.append(tmp_path / f"{stem}.ipynb")
        nbformat.write(_notebook(), paths[-1])
    monkeypatch.setattr(rn, "run", lambda p: pytest.fail(f"{p.name} ran although README lacks a row"))
    with pytest.raises(ValueError, match="04_delta"):
        rn.main([*map(str, paths), "--readme", str(readme)])
    assert readme.read_text(encoding="utf-8") == README
    with pytest.raises(FileNotFoundError, match="05_missing"):
        rn.main([str(tmp_path / "05_missing.ipynb"), "--no-readme"])


def test_main_executes_a_notebook_and_records_its_run_time(tmp_path):
    """One real execution: a one-cell notebook in a fresh python3 kernel."""
    readme = tmp_path / "README.md"
    readme.write_text(README, encoding="utf-8")
    path = tmp_path / "01_alpha.ipynb"
    nbformat.write(_notebook(header="# 01 · Alpha\n\n*Run time: 999 s on 2 CPU cores, measured by `make notebooks`.*"),
                   path)
    assert rn.main([str(path), "--readme", str(readme)]) == 0
    nb = nbformat.read(path, as_version=4)
    assert nb.cells[1].execution_count == 1 and nb.cells[1].outputs[0]["text"] == "2\n"
    lines = rn.RUNTIME_LINE.findall(nb.cells[0].source)
    assert len(lines) == 1 and "999 s" not in nb.cells[0].source
    assert f"on {os.cpu_count()} CPU" in nb.cells[0].source
    row = _row(readme.read_text(encoding="utf-8"), "01_alpha")
    assert row.startswith("| 01 | [01_alpha]") and "~11 s" not in row and row.endswith(" s |")
    assert nb.metadata["kernelspec"]["name"] == "python3"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["01_alpha.ipynb", "README.md"]  # no temporaries


# ----------------------------------------------------------------------------- make lab


def _make_lab(*variables: str) -> str:
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "LAB_UID")}
    out = subprocess.run(["make", "-n", "-C", str(ROOT), "lab", *variables], capture_output=True, text=True,
                         env=env, check=True).stdout
    return next(line for line in out.splitlines() if "jupyter lab" in line)


@pytest.mark.parametrize("uid, root", [("0", True), ("1000", False), ("501", False)])
def test_make_lab_allows_root_only_as_root(uid, root):
    line = _make_lab(f"LAB_UID={uid}")
    assert ("--allow-root" in line) is root, line
    assert "--notebook-dir=notebooks" in line


def test_make_lab_reads_the_uid_of_the_caller():
    assert ("--allow-root" in _make_lab()) is (os.getuid() == 0)
