"""The documentation site (issue 28): it builds without a warning, and every exported name has an entry.

``make test`` installs the ``docs`` extra (Sphinx, MyST, numpydoc); without it the build tests skip.
"""

import importlib
import importlib.util
import os
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TOOLS = ("sphinx", "myst_parser", "numpydoc")


def _missing_tools() -> list[str]:
    return [t for t in TOOLS if importlib.util.find_spec(t) is None]


needs_tools = pytest.mark.skipif(bool(_missing_tools()), reason=f"the docs extra is not installed (missing "
                                 f"{', '.join(_missing_tools())}): pip install -e '.[docs]', as make test does")


def _public_packages() -> list[str]:
    """Every package of qguide, found here independently of the generator in docs/_ext."""
    import qguide

    found = [m.name for m in pkgutil.walk_packages(qguide.__path__, "qguide.") if m.ispkg]
    return ["qguide", *sorted(n for n in found if not any(p.startswith("_") for p in n.split(".")))]


def _exported(pkg: str) -> list[str]:
    module = importlib.import_module(pkg)
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return sorted(n for n, obj in vars(module).items() if not n.startswith("_") and callable(obj)
                  and getattr(obj, "__module__", None) == pkg)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """One build of the site as ``make docs`` does it (a warning fails it), into a fresh folder."""
    out = tmp_path_factory.mktemp("docs")
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONWARNINGS="ignore::DeprecationWarning")
    r = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html",
                        "-d", str(out / "doctrees"), str(DOCS), str(out / "html")],
                       capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    return r, out / "html"


@needs_tools
def test_docs_build_without_warnings(site):
    r, html = site
    warnings = [ln for ln in r.stderr.splitlines() if "WARNING" in ln or "ERROR" in ln]
    assert r.returncode == 0 and not warnings, "\n".join(warnings[:30]) or r.stderr[-3000:]
    assert (html / "index.html").is_file()


@needs_tools
def test_every_exported_name_has_a_reference_entry(site):
    """Each name of each package's ``__all__`` (or, without one, each public function or class its
    ``__init__`` defines) is an object of the site's inventory under ``package.name``."""
    from sphinx.util.inventory import InventoryFile

    r, html = site
    assert r.returncode == 0, r.stderr[-3000:]
    with open(html / "objects.inv", "rb") as f:
        inv = InventoryFile.load(f, "", os.path.join)
    documented = {name for role, entries in inv.items() if role.startswith("py:") for name in entries}
    packages = _public_packages()
    assert {"qguide", "qguide.patterns", "qguide.pipeline"} <= set(packages)
    missing = [f"{p}.{n}" for p in packages for n in _exported(p) if f"{p}.{n}" not in documented]
    assert not missing, f"no reference entry for {missing}"
    assert "qguide.patterns.gaussian_sampling" in documented and "qguide.Sampler" in documented


@needs_tools
def test_docstrings_render_in_the_reference(site):
    """The reference pages carry the numpydoc sections, not just the names."""
    r, html = site
    page = (html / "reference" / "api" / "qguide.patterns.html").read_text(encoding="utf-8")
    assert "gaussian_sampling" in page and "Parameters" in page and "Returns" in page


def _fake_layout(tmp_path: Path) -> str:
    """A package laid out as the integrator's move will lay out qguide: the same class exported by
    the top level and by a subpackage, a module under the subpackage, a private module."""
    root = tmp_path / "fakeq"
    (root / "sensor").mkdir(parents=True)
    (root / "__init__.py").write_text('"""Top."""\nfrom fakeq.sensor import Sampler\n__all__ = ["Sampler"]\n')
    (root / "sensor" / "__init__.py").write_text('"""Sensor."""\nfrom fakeq.sensor.sampler import Sampler\n'
                                                  '__all__ = ["Sampler", "LIMIT"]\nLIMIT = 3\n')
    (root / "sensor" / "sampler.py").write_text('"""Sampler module."""\n\n\nclass Sampler:\n    """S."""\n\n\n'
                                                 'def helper():\n    """H."""\n')
    (root / "_private.py").write_text('def hidden():\n    """No."""\n')
    return "fakeq"


def test_reference_pages_follow_the_layout(tmp_path, monkeypatch):
    """The generator finds packages and modules by walking (no list of module paths), documents a
    re-exported object once and aliases it elsewhere, and skips private modules."""
    pytest.importorskip("sphinx", reason="the docs extra is not installed (sphinx)")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(DOCS / "_ext"))
    import apigen

    name = _fake_layout(tmp_path)
    written = apigen.write_pages(tmp_path / "src", root=name)
    assert written == ["fakeq", "fakeq.sensor", "fakeq.sensor.sampler"]
    pages = {p.stem: p.read_text() for p in (tmp_path / "src" / "reference" / "api").glob("*.rst")}
    assert set(pages) == set(written)
    assert ".. autoclass:: Sampler" in pages["fakeq"]  # first exporter in walking order: in full
    assert ".. py:class:: Sampler" in pages["fakeq.sensor"] and "fakeq.Sampler" in pages["fakeq.sensor"]
    assert ".. autodata:: LIMIT" in pages["fakeq.sensor"]
    sampler_page = pages["fakeq.sensor.sampler"]
    assert ".. autofunction:: helper" in sampler_page and "Sampler" not in sampler_page.split("automodule")[1]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(encoding="utf-8"), flags=re.S)


def test_api_page_examples_run(tmp_path):
    """docs/api.md's Python examples run as they are written (the README's are tests/test_readme.py's)."""
    blocks = _python_blocks(DOCS / "api.md")
    assert len(blocks) >= 2
    script = tmp_path / "api_examples.py"
    script.write_text("\n\n".join(blocks), encoding="utf-8")
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]
