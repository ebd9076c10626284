"""Write the API reference pages from the packages themselves (issue 28).

Nothing here names a module: at ``builder-inited`` every package under ``qguide`` is found by
walking it (``pkgutil``), and each gets one page, ``reference/api/<package>.rst``, that documents
the names of its ``__all__`` (or, for a package without one, the public functions and classes its
``__init__`` defines). Modules that move between packages therefore move in the reference with
them. An object exported by several packages is documented in full once (the first package in
walking order) and as a short alias entry elsewhere, so that every exported name has an entry of
its own and Sphinx sees no duplicate description.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import shutil
from pathlib import Path

from sphinx.util import logging

LOG = logging.getLogger(__name__)

ROOT_PACKAGE = "qguide"
OUT = Path("reference") / "api"  # relative to the documentation's source folder


def _walk(root: str) -> list[pkgutil.ModuleInfo]:
    def unimportable(name):  # a package that does not import would be missing from the reference
        raise ImportError(f"{name} does not import, so it cannot be documented")

    pkg = importlib.import_module(root)
    return [m for m in pkgutil.walk_packages(pkg.__path__, root + ".", onerror=unimportable)
            if not any(part.startswith("_") for part in m.name.split("."))]


def packages(root: str = ROOT_PACKAGE) -> list[str]:
    """Every public package under ``root`` (``root`` first), sorted by dotted name."""
    return [root, *sorted(m.name for m in _walk(root) if m.ispkg)]


def modules(root: str = ROOT_PACKAGE) -> list[str]:
    """Every public module under ``root`` that is not a package, sorted by dotted name."""
    return sorted(m.name for m in _walk(root) if not m.ispkg)


def exported_names(module) -> list[str]:
    """``module.__all__``, or the public functions and classes the module itself defines."""
    names = getattr(module, "__all__", None)
    if names is not None:
        return list(names)
    return sorted(n for n, obj in vars(module).items()
                  if not n.startswith("_") and (inspect.isclass(obj) or inspect.isfunction(obj))
                  and getattr(obj, "__module__", None) == module.__name__)


def _kind(obj) -> str:
    if inspect.isclass(obj):
        return "class"
    if inspect.ismodule(obj):
        return "module"
    if callable(obj):
        return "function"
    return "data"


def _entry(pkg: str, name: str, obj, first: str | None) -> list[str]:
    """The reST for one exported name: autodoc in full, or an alias of ``first``."""
    kind = _kind(obj)
    if kind == "module":
        return [f".. py:data:: {name}", "", f"   The module :py:mod:`{obj.__name__}`.", ""]
    if first is not None:
        role = {"class": "class", "function": "func"}.get(kind, "data")
        directive = "function" if kind == "function" else kind
        return [f".. py:{directive}:: {name}", "", f"   The same object as :py:{role}:`{first}`.", ""]
    if kind == "class":
        return [f".. autoclass:: {name}", "   :members:", "   :show-inheritance:", ""]
    if kind == "function":
        return [f".. autofunction:: {name}", ""]
    return [f".. autodata:: {name}", "   :no-value:", ""]


def _page(pkg: str, seen: dict[int, str], *, skip_seen: bool = False) -> str | None:
    module = importlib.import_module(pkg)
    names = exported_names(module)
    for name in [n for n in names if not hasattr(module, n)]:
        LOG.warning("%s.__all__ names %r, which the module does not define", pkg, name)
        names.remove(name)
    if skip_seen:  # a module's page: only what no package exports
        names = [n for n in names if id(getattr(module, n)) not in seen]
        if not names:
            return None
    title = f"``{pkg}``"
    lines = [title, "=" * len(title), "", f".. automodule:: {pkg}", "   :no-members:", "",
             f".. currentmodule:: {pkg}", ""]
    if names:
        lines += [".. autosummary::", "   :nosignatures:", "", *[f"   {n}" for n in names], ""]
    for name in names:
        obj = getattr(module, name)
        first = seen.get(id(obj)) if _kind(obj) in ("class", "function") else None
        lines += _entry(pkg, name, obj, first)
        if first is None and _kind(obj) in ("class", "function"):
            seen[id(obj)] = f"{pkg}.{name}"
    return "\n".join(lines)


def write_pages(srcdir: Path, root: str = ROOT_PACKAGE) -> list[str]:
    """Write the reference pages into ``srcdir/reference/api`` (emptied first); the modules they document.

    One page per package of ``root`` (its exported names), then one per other public module for
    the public names of it that no package exports (a module none of whose names is left gets no
    page: its objects are documented where a package exports them).
    """
    out = srcdir / OUT
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    seen: dict[int, str] = {}
    pkgs = packages(root)
    for pkg in pkgs:
        (out / f"{pkg}.rst").write_text(_page(pkg, seen) + "\n", encoding="utf-8")
    written = list(pkgs)
    for mod in modules(root):
        page = _page(mod, seen, skip_seen=True)
        if page is not None:
            (out / f"{mod}.rst").write_text(page + "\n", encoding="utf-8")
            written.append(mod)
    return written


def _on_builder_inited(app) -> None:
    write_pages(Path(app.srcdir))


def setup(app):
    app.connect("builder-inited", _on_builder_inited)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
