"""The package layout of issue 28: grouped by what it serves, no two modules share a name, old paths still work."""

import importlib
import sys
import warnings
from pathlib import Path

import pytest

import qguide

SRC = Path(qguide.__file__).resolve().parent
TOP_PACKAGES = {"cli", "core", "data", "evaluate", "nets", "patterns", "pipeline", "predictors", "rgb2q", "sensor",
                "training", "presets"}
TOP_MODULES = {"__init__.py", "__main__.py", "metrics.py", "qmaps.py", "toy1d.py"}


def _modules():
    return [p for p in SRC.rglob("*.py") if "__pycache__" not in p.parts]


def test_no_two_modules_share_a_name():
    seen = {}
    for p in _modules():
        if p.name in {"__init__.py", "__main__.py"}:
            continue
        seen.setdefault(p.stem, []).append(str(p.relative_to(SRC)))
    twins = {k: v for k, v in seen.items() if len(v) > 1}
    assert not twins, f"modules sharing a name: {twins}"


def test_top_level_is_grouped():
    top = {p.name for p in SRC.iterdir() if p.suffix == ".py"}
    assert top == TOP_MODULES, f"top-level modules: {sorted(top)}"
    packages = {p.name for p in SRC.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert packages == TOP_PACKAGES, sorted(packages)


@pytest.mark.parametrize("old, new", sorted(qguide._MOVED.items()))
def test_old_module_paths_still_import_with_a_warning(old, new):
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert mod is importlib.import_module(new)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught)


def test_public_names_of_the_readme_keep_working():
    from qguide import Sampler
    from qguide.evaluate import aggregate_tables  # the protocol's functions, re-exported by the package
    from qguide.sensor.sampler import Sampler as S2

    assert Sampler is S2 and callable(aggregate_tables)


def test_python_dash_m_qguide_is_the_command_line():
    import subprocess
    r = subprocess.run([sys.executable, "-m", "qguide", "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert qguide.__version__ in r.stdout + r.stderr
