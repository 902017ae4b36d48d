"""Which optional extra provides which import, and a one-line error when one is missing.

``pip install atmom`` installs the optimizers only (jax, optax, numpy, scipy). The rest of the
project needs an extra: the BC stack ``[bc]``, the environments ``[envs]``, the reproduction
``[experiments]``, MuJoCo Warp ``[warp]``, the Minari export ``[minari]``. A module that needs one
imports it inside :func:`needs_extra`::

    with needs_extra("bc"):
        import flax.linen as nn

so that, without the extra, the import fails with one line naming it instead of a bare
``No module named 'flax'``; console scripts (:func:`export_command`) stop so before any import.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import sys
from collections.abc import Iterator

# Top-level import name -> the extra that installs it (and the distribution's name, for messages).
PROVIDED_BY: dict[str, tuple[str, str]] = {
    "flax": ("bc", "flax"), "orbax": ("bc", "orbax-checkpoint"), "h5py": ("bc", "h5py"),
    "tqdm": ("bc", "tqdm"), "mujoco": ("envs", "mujoco"), "brax": ("envs", "brax"),
    "matplotlib": ("experiments", "matplotlib"), "PIL": ("experiments", "Pillow"),
    "imageio": ("experiments", "imageio"), "imageio_ffmpeg": ("experiments", "imageio-ffmpeg"),
    "warp": ("warp", "warp-lang"), "minari": ("minari", "minari"),
    "gymnasium": ("minari", "gymnasium"),
}

# Each extra and the extras it includes (pyproject.toml's `atmom[...]` self-references).
INCLUDES: dict[str, tuple[str, ...]] = {
    "bc": ("bc",), "envs": ("bc", "envs"), "experiments": ("bc", "envs", "experiments"),
    "warp": ("bc", "envs", "warp"), "minari": ("bc", "minari"),
}
EXTRAS = tuple(INCLUDES)


def install_hint(extra: str) -> str:
    """The command installing ``extra``, e.g. ``pip install "atmom[bc]"``."""
    if extra not in EXTRAS:
        raise ValueError(f"unknown extra {extra!r}; known: {', '.join(EXTRAS)}")
    return f'pip install "atmom[{extra}]"'


class MissingExtraError(ModuleNotFoundError):
    """An import of an optional extra's package failed because the package is not installed."""


@contextlib.contextmanager
def needs_extra(extra: str, what: str | None = None) -> Iterator[None]:
    """Turn a missing package of the extras (:data:`PROVIDED_BY`) into a one-line error naming
    ``extra``, the extra of the importing module ``what`` (default: the extra). An installed
    package that fails to import for another reason raises its own error unchanged."""
    hint = install_hint(extra)
    try:
        yield
    except ModuleNotFoundError as err:
        top = (err.name or "").partition(".")[0]
        if top not in PROVIDED_BY or isinstance(err, MissingExtraError):
            raise
        raise MissingExtraError(f"{what or f'atmom[{extra}]'} needs {PROVIDED_BY[top][1]}, which "
                                f"is not installed: {hint}", name=err.name) from None


def missing(extra: str) -> list[str]:
    """The distributions of ``extra`` (and the extras it includes) that are not installed (looked
    up, not imported)."""
    install_hint(extra)  # checks the name
    out = []
    for top, (provider, dist) in PROVIDED_BY.items():
        if provider not in INCLUDES[extra]:
            continue
        try:
            found = importlib.util.find_spec(top) is not None
        except ImportError:
            found = False
        if not found:
            out.append(dist)
    return out


def require(extra: str, what: str | None = None, *, not_needed: tuple[str, ...] = ()) -> None:
    """Raise :class:`MissingExtraError` in one line if a package of ``extra`` is not installed,
    so that a long run stops before its work; ``not_needed`` names distributions of the extra
    that the caller never imports (their absence is no error)."""
    absent = [d for d in missing(extra) if d not in not_needed]
    if absent:
        who = what or f"atmom[{extra}]"
        raise MissingExtraError(f"{who} needs {', '.join(absent)}, which "
                                f"{'is' if len(absent) == 1 else 'are'} not installed: "
                                f"{install_hint(extra)}")


def _command(prog: str, module: str, extra: str, not_needed: tuple[str, ...] = ()) -> int:
    """Run ``module``'s ``main()`` as the console script ``prog``, or say in one line on stderr
    which packages of ``extra`` are missing (exit status 2, as for a bad command line)."""
    try:
        require(extra, prog, not_needed=not_needed)
    except MissingExtraError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return importlib.import_module(module).main()


def export_command() -> int:
    """``atmom-export``: ``python -m atmom.bc.export`` (``[minari]``; of ``[bc]`` only h5py)."""
    return _command("atmom-export", "atmom.bc.export", "minari",
                    not_needed=("flax", "orbax-checkpoint", "tqdm"))
