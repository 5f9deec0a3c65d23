"""API reference from the docstrings: one pdoc call over every public module of `momentba_plugin`.

    .venv/bin/python docs/build_api.py [--out build/api]          (what `make api-docs` runs)

pdoc (the `docs` extra: `pip install -e .[docs]`) imports each module and renders its docstrings
to static HTML; open OUT/index.html. Private modules (a name starting with an underscore, such as
the compiled `covariance._fastpeaks`) are left out. The packages define ``__all__``, so a page
lists the names a package exports; every module has a page of its own.
"""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
import warnings
from pathlib import Path


def public_modules(package: str = "momentba_plugin") -> list[str]:
    """``package`` and every importable submodule whose dotted name has no private part."""
    pkg = __import__(package)
    names = [package]
    for info in pkgutil.walk_packages(pkg.__path__, package + "."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


def resolve_lazy_exports(modules: list[str]) -> None:
    """Bind the names a package exports lazily (a module-level ``__getattr__``) in its namespace, so
    that pdoc, which reads ``__all__`` names from the module's dict, documents them where exported."""
    for name in modules:
        module = importlib.import_module(name)
        if hasattr(module, "__getattr__"):
            for export in getattr(module, "__all__", ()):
                setattr(module, export, getattr(module, export))


def build(out_dir) -> Path:
    """Render the reference into ``out_dir``; returns the path of its index.html."""
    import pdoc
    import pdoc.render

    out = Path(out_dir)
    modules = public_modules()
    resolve_lazy_exports(modules)
    pdoc.render.configure(docformat="markdown", show_source=False, footer_text="MomentBA API reference")
    with warnings.catch_warnings():
        # pdoc walks the subpackages without __all__ itself; naming their modules again is harmless
        warnings.filterwarnings("ignore", message="The module specification .* adds a module named")
        pdoc.pdoc(*modules, output_directory=out)
    return out / "index.html"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="build/api", help="output folder (default build/api, git-ignored)")
    args = ap.parse_args(argv)
    try:
        import pdoc  # noqa: F401
    except ImportError:
        print("docs/build_api.py: pdoc is not installed; pip install -e .[docs]", file=sys.stderr)
        return 2
    print(f"wrote {build(args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
