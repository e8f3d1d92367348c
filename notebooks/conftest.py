"""nbval settings for the notebooks, so that plain ``pytest --nbval notebooks/`` runs them as CI does.

The unit tests (``tests/``) do not load nbval's options; they live here, for the notebook run only:
the kernel is the current environment (``--nbval-current-env``), outputs are sanitised with
``nbval_sanitize.cfg`` (run-dependent paths and timings), each cell may take 300 s, and stderr (warnings,
progress) is not compared. Options given on the command line win.
"""

from pathlib import Path

SANITIZE = Path(__file__).with_name("nbval_sanitize.cfg")
CELL_TIMEOUT_S = 300


def pytest_configure(config):
    opt = config.option
    if not getattr(opt, "nbval", False) and not getattr(opt, "nbval_lax", False):
        return
    opt.nbval_current_env = True
    if opt.nbval_sanitize_with is None:
        opt.nbval_sanitize_with = str(SANITIZE)
    if float(opt.nbval_cell_timeout) == 2000:  # nbval's default: not given
        opt.nbval_cell_timeout = CELL_TIMEOUT_S


def pytest_collectstart(collector):
    if collector.fspath and collector.fspath.ext == ".ipynb":
        collector.skip_compare += ("text/html", "application/javascript", "stderr")
