"""Execute notebooks top to bottom, store their outputs in place and record their run times (``make notebooks``).

    python tools/run_notebooks.py                          # every notebooks/NN_*.ipynb
    python tools/run_notebooks.py notebooks/01_*.ipynb     # some
    python tools/run_notebooks.py --no-readme notebooks/02_*.ipynb   # leave README.md alone

Runs each notebook in a fresh ``python3`` kernel of this interpreter, from the notebook's folder (as
nbval does), keeps execution counts (nbval compares nothing in cells without one), strips volatile
metadata, and prints the wall time per notebook. A cell that raises stops the run unless the cell is
tagged ``raises-exception``.

The measured wall time is written in two places, so that no run time is ever typed by hand:

* the notebook's first markdown cell holds exactly one line of the form
  ``*Run time: 23 s on 2 CPU cores, measured by `make notebooks`.*`` (:data:`RUNTIME_LINE`): an
  existing such line is replaced, otherwise the line is appended as the cell's last paragraph; the core
  count is ``os.cpu_count()`` of the machine that ran it;
* the notebook's row of README.md's notebook table, in the column headed ``run time (N CPU cores)``:
  the ``~N s`` value of that cell is replaced (a note after it, such as ``(after 07)``, is kept), and
  the header's core count is set to this machine's. A notebook without a row in that table is an error,
  reported before anything runs. The README is rewritten atomically (temporary file, then rename).

Notebooks are written atomically too, and only after a successful run.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import nbformat

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
VOLATILE_CELL_KEYS = ("execution", "collapsed", "scrolled", "ExecuteTime")

RUNTIME_LINE = re.compile(r"^\*Run time: [^\n]*measured by `?make notebooks`?\.?\*[ \t]*$", re.MULTILINE)
"""A run-time line written by this tool (any number, any core count)."""

RUNTIME_HEADER = re.compile(r"^run time \((\d+) CPU cores?\)$")
"""The header of README.md's run-time column."""

RUNTIME_VALUE = re.compile(r"~\s*\d+(\.\d+)?\s*s\b")
"""The value inside a run-time table cell, e.g. ``~7 s`` in ``~25 s (after 07)``."""


def cpu_count() -> int:
    return os.cpu_count() or 1


def runtime_line(seconds: float, cores: int | None = None) -> str:
    """The header line for a run of ``seconds``: ``*Run time: 23 s on 2 CPU cores, measured by `make notebooks`.*``."""
    cores = cpu_count() if cores is None else cores
    return f"*Run time: {max(1, round(seconds))} s on {cores} CPU core{'s' if cores != 1 else ''}, " \
           "measured by `make notebooks`.*"


def set_runtime_line(source: str, line: str) -> str:
    """``source`` (a markdown cell) with exactly one run-time line, ``line``.

    The first existing run-time line is replaced in place and any further ones are removed; without one,
    ``line`` is appended as a new last paragraph.
    """
    if not RUNTIME_LINE.fullmatch(line):
        raise ValueError(f"line: expected a run-time line matching {RUNTIME_LINE.pattern!r}, got {line!r}")
    lines = source.split("\n")
    hits = [i for i, text in enumerate(lines) if RUNTIME_LINE.fullmatch(text)]
    if not hits:
        return source.rstrip() + "\n\n" + line
    lines[hits[0]] = line
    for i in reversed(hits[1:]):  # duplicates go, with the blank line that separated them
        del lines[i]
        if 0 < i <= len(lines) and lines[i - 1] == "" and (i == len(lines) or lines[i] == ""):
            del lines[i - 1]
    return "\n".join(lines)


def set_notebook_runtime(nb: nbformat.NotebookNode, seconds: float, cores: int | None = None) -> None:
    """Write the run-time line into ``nb``'s first markdown cell (in memory)."""
    for cell in nb.cells:
        if cell.cell_type == "markdown":
            cell.source = set_runtime_line(cell.source, runtime_line(seconds, cores))
            return
    raise ValueError("notebook: expected a markdown header cell to hold the run time, found no markdown cell")


def _cells(row: str) -> list[str]:
    """The cells of a markdown table row ``| a | b |`` (without the outer pipes)."""
    return [c.strip() for c in row.strip().strip("|").split("|")]


def _runtime_table(lines: list[str]) -> tuple[int, int, int]:
    """(header line index, column index, index after the table's last row) of README's run-time table."""
    found = []
    for i, line in enumerate(lines):
        if line.lstrip().startswith("|"):
            cols = [k for k, c in enumerate(_cells(line)) if RUNTIME_HEADER.match(c)]
            if cols:
                found.append((i, cols[0]))
    if len(found) != 1:
        raise ValueError("README: expected exactly one table with a 'run time (N CPU cores)' column, "
                         f"found {len(found)}")
    header, col = found[0]
    end = header + 1
    while end < len(lines) and lines[end].lstrip().startswith("|"):
        end += 1
    return header, col, end


def _find_row(lines: list[str], start: int, end: int, stem: str) -> int:
    """The index of the table row (between ``start`` and ``end``) that names notebook ``stem``."""
    hits = [i for i in range(start, end) if re.search(rf"(?<![\w-]){re.escape(stem)}(?![\w-])", lines[i])]
    if len(hits) != 1:
        raise ValueError(f"README: expected one row for notebook {stem!r} in the run-time table, found {len(hits)}"
                         " (add the notebook's row to README.md's notebook table)")
    return hits[0]


def check_readme_rows(readme_text: str, stems: list[str]) -> None:
    """Raise ``ValueError`` unless README's run-time table has exactly one row for each notebook stem."""
    lines = readme_text.splitlines()
    header, _, end = _runtime_table(lines)
    for stem in stems:
        _find_row(lines, header + 2, end, stem)


def set_readme_runtime(readme_text: str, stem: str, seconds: float, cores: int | None = None) -> str:
    """``readme_text`` with notebook ``stem``'s run-time cell set to ``~N s`` and the header to ``cores``."""
    cores = cpu_count() if cores is None else cores
    lines = readme_text.splitlines(keepends=True)
    bare = [line.rstrip("\r\n") for line in lines]
    header, col, end = _runtime_table(bare)
    row = _find_row(bare, header + 2, end, stem)

    def replace_cell(line: str, new) -> str:
        parts = line.split("|")  # parts[0] is before the first pipe, parts[k + 1] is cell k
        if len(parts) < col + 3:
            raise ValueError(f"README: row {line.strip()!r} has no run-time column (column {col + 1})")
        old = parts[col + 1]
        parts[col + 1] = f" {new(old.strip())} "
        return "|".join(parts)

    value = f"~{max(1, round(seconds))} s"
    eol = lines[row][len(bare[row]):]
    lines[row] = replace_cell(bare[row], lambda old: RUNTIME_VALUE.sub(value, old, count=1)
                              if RUNTIME_VALUE.search(old) else value) + eol
    eol = lines[header][len(bare[header]):]
    unit = f"core{'s' if cores != 1 else ''}"
    lines[header] = replace_cell(bare[header], lambda old: f"run time ({cores} CPU {unit})") + eol
    return "".join(lines)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o777)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def clean(nb: nbformat.NotebookNode) -> None:
    """Normalise metadata so that re-running gives a minimal diff."""
    nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python", "name": "python3"}
    nb.metadata.pop("widgets", None)
    nb.metadata["language_info"] = {"name": "python"}
    for cell in nb.cells:
        for key in VOLATILE_CELL_KEYS:
            cell.metadata.pop(key, None)


def run(path: Path, timeout: int = 600) -> float:
    """Execute the notebook at ``path``, write its outputs and run-time line back; return the wall time (s)."""
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    elapsed = time.perf_counter() - t0
    clean(nb)
    set_notebook_runtime(nb, elapsed)
    text = nbformat.writes(nb)
    write_atomic(path, text if text.endswith("\n") else text + "\n")
    return elapsed


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="default: every notebooks/NN_*.ipynb")
    parser.add_argument("--readme", type=Path, default=README, help="the README whose table gets the run times")
    parser.add_argument("--no-readme", action="store_true", help="write the run times into the notebooks only")
    args = parser.parse_args(argv)
    paths = args.notebooks or sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"notebooks: {p} does not exist")
    if not args.no_readme:  # fail before hours of execution, not after
        check_readme_rows(args.readme.read_text(encoding="utf-8"), [p.stem for p in paths])
    for p in paths:
        seconds = run(p)
        print(f"{p.name}: {seconds:.1f} s", flush=True)
        if not args.no_readme:
            text = args.readme.read_text(encoding="utf-8")
            write_atomic(args.readme, set_readme_runtime(text, p.stem, seconds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
