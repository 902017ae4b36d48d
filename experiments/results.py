"""Result files: the per-row files a run resumes from, the experiment's JSON, its environment.

Layout under ``<out>``:

* ``<name>/rows/<mix>__<row>__seeds<first>-<last>.json``: one trained and evaluated row (one
  chunk of its seeds), with the fingerprint of everything that determines its numbers (the digest
  of the pairs it trained on among them); written as soon as the row is done, so an interrupted
  run loses at most the row it was on; ``data<seed>__<mix>__...`` for a dataset replicate of
  generator seed ``<seed>`` other than 0;
* ``<name>.json`` and ``figures/<name>.png``: assembled from the row files once every row is there.

Every file lands by an atomic rename (:mod:`atmom._io`). Row files and result files carry the
SHA-256 of everything else in them (``"sha256"``), checked on read with their schema version and
shape: a damaged or edited row is computed again, a damaged result refused, in one line each.
"""

from __future__ import annotations

import functools
import glob
import hashlib
import importlib.metadata
import json
import logging
import os
import platform
import re
import subprocess
import sys

import jax
import numpy as np

import atmom
from atmom._io import atomic_write_bytes
from atmom.cli import check_terminated, check_writable_folder

SCHEMA_VERSION = 2
# Result files this code summarises (1: no paired tests recorded).
READABLE_SCHEMA_VERSIONS = (1, 2)
# 2: with the file's sha256 (1: without; docs/results/migrate_rows.py converts such files).
ROW_SCHEMA_VERSION = 2
# A result file's sections that a summary reads, with their types.
RESULT_SECTIONS = {"name": str, "config": dict, "environment": dict, "evaluation": dict,
                   "conditions": list, "claims": list, "timings": dict}
logger = logging.getLogger("experiments")


class StoredFileError(ValueError):
    """A row or result file is unreadable, of another schema, or not what was written."""


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON-serialisable: {type(x).__name__}")


def to_json(payload: dict) -> bytes:
    return json.dumps(payload, indent=1, default=_json_default, allow_nan=False).encode()


def checksum(payload: dict) -> str:
    """SHA-256 of ``payload`` as its JSON file holds it (every number, string and key; its own
    ``"sha256"`` left out), whatever fields it has."""
    plain = {k: v for k, v in json.loads(to_json(payload)).items() if k != "sha256"}
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()


def sealed(payload: dict) -> bytes:
    """``payload`` as JSON, with its :func:`checksum` as ``"sha256"``."""
    return to_json({**payload, "sha256": checksum(payload)})


def read_sealed(path: str, version_key: str, versions, sections: dict) -> dict:
    """The JSON object at ``path`` if it is one, of a schema in ``versions`` (under
    ``version_key``), with ``sections`` of their types and an intact ``"sha256"``; else a
    one-line :class:`StoredFileError`."""
    try:
        with open(path) as f:
            stored = json.load(f)
    except (OSError, ValueError) as err:
        raise StoredFileError(f"{path}: unreadable ({type(err).__name__}: "
                              f"{str(err).splitlines()[0][:120]})") from None
    if not isinstance(stored, dict):
        raise StoredFileError(f"{path}: holds a JSON {type(stored).__name__}, not an object")
    if stored.get(version_key) not in versions:
        raise StoredFileError(f"{path}: {version_key} {stored.get(version_key)!r}, this code "
                              f"reads {', '.join(map(str, versions))}")
    for key, kind in sections.items():
        if not isinstance(stored.get(key), kind):
            raise StoredFileError(f"{path}: {key!r} is missing or not a JSON {kind.__name__}")
    if "sha256" not in stored:
        raise StoredFileError(f"{path}: no sha256 (written before files carried one; "
                              "docs/results/migrate_rows.py adds it)")
    if stored["sha256"] != checksum(stored):
        raise StoredFileError(f"{path}: its content does not match its sha256 (damaged or "
                              "edited)")
    return stored


def write_result(out: str, name: str, payload: dict, figure_png: bytes) -> tuple[str, str]:
    """Write ``<out>/figures/<name>.png`` and ``<out>/<name>.json`` (with its sha256).

    Both are rendered in memory before anything touches the disk and each lands by a rename, so an
    interruption leaves the previous result (or none), never a partial file.
    """
    check_terminated()  # a Ctrl-C that Python dropped while the rows ran: no result after it
    data = sealed(payload)
    png_path = os.path.join(out, "figures", f"{name}.png")
    json_path = os.path.join(out, f"{name}.json")
    atomic_write_bytes(png_path, figure_png)
    atomic_write_bytes(json_path, data)
    return json_path, png_path


def fingerprint(identity: dict) -> str:
    """A short hash of a JSON-able ``identity``: equal exactly when the identities are equal."""
    text = json.dumps(identity, sort_keys=True, default=_json_default)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def row_path(out: str, name: str, mix_label: str, row: str, first: int, last: int, *,
             dataset_seed: int = 0) -> str:
    """A row file's path; a dataset replicate of generator seed ``dataset_seed`` other than 0
    (the seed of every study before replicates) prefixes the name with ``data<seed>__``."""
    data = f"data{dataset_seed}__" if dataset_seed else ""
    return os.path.join(out, name, "rows", f"{data}{mix_label}__{row}__seeds{first}-{last}.json")


def stored_seed_ranges(out: str, name: str, mix_label: str, row: str, *,
                       dataset_seed: int = 0) -> list[tuple[int, int]]:
    """The ``(first, last)`` seed ranges of the files of one row that :func:`row_path` names and
    that exist, sorted."""
    prefix = row_path(out, name, mix_label, row, 0, 0,
                      dataset_seed=dataset_seed).removesuffix("0-0.json")
    found = []
    for path in glob.glob(glob.escape(prefix) + "*.json"):
        m = re.fullmatch(r"(\d+)-(\d+)\.json", path[len(prefix):])
        if m is not None:
            found.append((int(m[1]), int(m[2])))
    return sorted(found)


def load_row(path: str, identity: dict, *alternatives: dict) -> dict | None:
    """The row entry stored at ``path`` if it was computed under ``identity`` (or one of
    ``alternatives``), else ``None`` (missing, computed under another config, or damaged: then
    with one one-line warning)."""
    if not os.path.exists(path):
        return None
    try:
        stored = read_sealed(path, "row_schema_version", (ROW_SCHEMA_VERSION,),
                             {"fingerprint": str, "identity": dict, "entry": dict})
    except StoredFileError as err:
        logger.warning(f"{err}: computing the row again")
        return None
    prints = {fingerprint(i) for i in (identity, *alternatives)}
    return stored["entry"] if stored["fingerprint"] in prints else None


def write_row(path: str, identity: dict, entry: dict) -> None:
    """Store one row; then stop if a Ctrl-C or SIGTERM arrived while it trained and Python
    dropped it (``atmom.cli.check_terminated``): the row is kept, no further row starts."""
    atomic_write_bytes(path, sealed({"row_schema_version": ROW_SCHEMA_VERSION,
                                     "fingerprint": fingerprint(identity),
                                     "identity": identity, "entry": entry}))
    check_terminated()


@functools.cache
def code_revision() -> dict:
    """The git commit of the code that runs, and whether its tracked files differ from it.

    From ``git`` where the package sits in a checkout; else from ``ATMOM_GIT_COMMIT`` (a copy of
    the tree without its ``.git``, e.g. on a remote machine); else ``None``s. Read once per
    process: the checkout may move on while a long run goes on, but the code in memory does not.
    """
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        commit = subprocess.run(["git", "-C", root, "rev-parse", "HEAD"], capture_output=True,
                                text=True, check=True, timeout=10).stdout.strip()
        status = subprocess.run(["git", "-C", root, "status", "--porcelain",
                                 "--untracked-files=no"], capture_output=True, text=True,
                                check=True, timeout=10).stdout
        return {"commit": commit, "dirty": bool(status.strip())}
    except (OSError, subprocess.SubprocessError):
        commit = os.environ.get("ATMOM_GIT_COMMIT") or None
        return {"commit": commit, "dirty": None}


# The CPU features XLA's CPU code generation depends on (another set, other float rounding).
_VECTOR_ISA = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16",
               "avx512_fp16", "amx_tile")


@functools.cache
def cpu_info() -> dict:
    """The host processor's model name and which of its vector extensions XLA may use (Linux's
    ``/proc/cpuinfo``; elsewhere the model from :func:`platform.processor` and no flags)."""
    model, flags = None, None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model is None:
                    model = value.strip()
                elif key == "flags" and flags is None:
                    flags = set(value.split())
    except OSError:
        pass
    return {"model": model or platform.processor() or None,
            "vector_isa": None if flags is None else [f for f in _VECTOR_ISA if f in flags]}


def environment_info() -> dict:
    """Package versions, the code's git revision, Python, platform, processor, JAX devices and
    numerics: what a run's float rounding may depend on."""
    versions = {}
    for pkg in ("jax", "jaxlib", "optax", "flax", "mujoco", "mujoco-mjx", "brax",
                "numpy", "h5py", "matplotlib"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            versions[pkg] = None
    # The module's own version: the package need not be installed to run (PYTHONPATH).
    versions = {"atmom": atmom.__version__, **versions}
    return {
        "versions": versions,
        "code": code_revision(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "jax_backend": jax.default_backend(),
        "devices": [f"{d.platform}:{getattr(d, 'device_kind', '?')}" for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "cpu": cpu_info(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "matmul_precision": str(jax.config.jax_default_matmul_precision),
    }


def check_out_dir(out: str) -> None:
    """Create ``out`` if needed; raise ``ValueError`` when it cannot be written."""
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as err:
        raise ValueError(f"cannot create output folder {out!r}: {err.strerror}") from None

    check_writable_folder(out, "output folder")


def load_results(out: str, names) -> dict[str, dict]:
    """The experiment JSON files of ``names`` found in ``out``, keyed by name, each checked
    (:func:`read_sealed`: a one-line :class:`StoredFileError`)."""
    results = {}
    for name in names:
        path = os.path.join(out, f"{name}.json")
        if os.path.exists(path):
            results[name] = read_sealed(path, "schema_version", READABLE_SCHEMA_VERSIONS,
                                        RESULT_SECTIONS)
            if results[name]["name"] != name:
                raise StoredFileError(f"{path}: holds the results of {results[name]['name']!r}")
    return results
