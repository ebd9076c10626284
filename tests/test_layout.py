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
    assert mod.__spec__.name == new  # the new module keeps its own spec (a package stays one)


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


def _package_functions() -> dict[str, dict[str, object]]:
    """``name -> {package: function}`` of the public functions every package's ``__init__`` exports."""
    import inspect
    import pkgutil

    found: dict[str, dict[str, object]] = {}
    packages = ["qguide", *(m.name for m in pkgutil.walk_packages(qguide.__path__, "qguide.") if m.ispkg)]
    for pkg in packages:
        if any(part.startswith("_") for part in pkg.split(".")):
            continue
        mod = importlib.import_module(pkg)
        names = getattr(mod, "__all__", None) or [n for n in vars(mod) if not n.startswith("_")]
        for name in names:
            obj = inspect.getattr_static(mod, name, None)  # lazy torch-side names stay unloaded
            if inspect.isfunction(obj):
                found.setdefault(name, {})[pkg] = obj
    return found


def test_no_two_packages_export_a_function_of_the_same_name_and_another_meaning():
    """A name exported by several packages is one function re-exported, never two functions
    (``qguide.nets.available_models`` listed architectures, ``qguide.sensor.models.available_models``
    the shipped pretrained models)."""
    clashes = {name: sorted(by_pkg) for name, by_pkg in _package_functions().items()
               if len({(f.__module__, f.__qualname__) for f in by_pkg.values()}) > 1}
    assert not clashes, f"one name, several functions: {clashes}"
    found = _package_functions()
    assert set(found["available_networks"]) == {"qguide.nets"}
    assert set(found["available_models"]) == {"qguide.sensor.models"}


def test_the_old_name_of_available_networks_warns_and_still_works():
    from qguide.nets import available_networks
    from qguide.sensor.models import available_models as pretrained

    for module in ("qguide.nets", "qguide.nets.registry"):
        with pytest.warns(DeprecationWarning, match=f"{module}.available_networks"):
            old = getattr(importlib.import_module(module), "available_models")
        assert old("depth") == available_networks("depth") and "fusionnet" in old()
    assert "fusionnet" not in pretrained()  # the pretrained models are another list
