"""Build the API reference of ``atmom`` from its docstrings with pdoc (HTML, not committed).

    pip install -e ".[dev]"
    python docs/make_api_docs.py --out docs/api      # then open docs/api/index.html

Every warning pdoc gives (an unresolvable cross-reference, an annotation it cannot parse, a module
it cannot import ...) is an error: the build exits 1 after listing them, so the reference never
silently loses a part. ``tests/test_packaging.py`` builds it the same way.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys
import warnings
from pathlib import Path

PACKAGE = "atmom"
DOCFORMAT = "google"  # Args:/Returns:/Raises: sections, and reST roles such as :func:
# Warnings that come from pdoc's limits, not from our docstrings or annotations; any other fails.
# 1. optax's recursive alias (optax.Updates, .Params, .OptState are Union[..., 'ArrayTree']) names
#    itself in a string that only resolves inside optax: pdoc shows such annotations as written.
_OPTAX_ALIAS = re.compile(r"^Error parsing type annotation .* Import of ArrayTree failed: "
                          r"name 'ArrayTree' is not defined$", re.S)
# 2. A NamedTuple's generated __init__ is evaluated outside its module, so pdoc cannot resolve a
#    string annotation of its fields there, even when the name exists in the module (checked).
_NAMEDTUPLE_INIT = re.compile(r"^Error parsing type annotation ForwardRef\('(\w+)'\) for "
                              r"([\w.]+)\.(\w+)\.__init__\. Import of \1 failed")


def _pdoc_limitation(message: str) -> bool:
    if _OPTAX_ALIAS.match(message):
        return True
    m = _NAMEDTUPLE_INIT.match(message)
    if not m:
        return False
    name, module, cls = m.groups()
    mod = sys.modules.get(module)
    owner = getattr(mod, cls, None)
    return (isinstance(owner, type) and issubclass(owner, tuple) and hasattr(owner, "_fields")
            and hasattr(mod, name))


def modules(package: str = PACKAGE) -> list[str]:
    """``package`` and its public submodules.

    pdoc follows ``__all__``, so it documents only the submodules whose name the package's
    ``__all__`` holds; the others are named here.
    """
    pkg = importlib.import_module(package)
    listed = set(getattr(pkg, "__all__", ()))
    # Subpackages without an __all__ (atmom.bc, atmom.optim) bring their submodules along.
    subs = [m.name for m in pkgutil.iter_modules(pkg.__path__, package + ".")
            if not m.name.rpartition(".")[2].startswith("_")
            and m.name.removeprefix(package + ".") not in listed]
    return [package, *sorted(subs)]


def build(out: Path, names: list[str] | None = None) -> list[str]:
    """Write the HTML reference of ``names`` (default: :func:`modules`) into ``out``; return
    pdoc's warnings (as text)."""
    import pdoc
    import pdoc.render

    pdoc.render.configure(docformat=DOCFORMAT, show_source=False, search=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pdoc.pdoc(*(names or modules()), output_directory=Path(out))
    # Only pdoc's own: those of the documented libraries' imports (JAX deprecations ...) are theirs.
    return [
        f"{w.category.__name__}: {w.message}"
        for w in caught
        if w.filename and "pdoc" in Path(w.filename).parts
        and not _pdoc_limitation(str(w.message))
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--out", default="docs/api", help="output folder (default: docs/api)")
    args = parser.parse_args(argv)
    problems = build(Path(args.out))
    for line in problems:
        print(f"error: {line}", file=sys.stderr)
    if problems:
        print(f"{len(problems)} pdoc warning(s), treated as errors", file=sys.stderr)
        return 1
    print(f"wrote {Path(args.out) / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
