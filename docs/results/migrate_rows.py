"""Bring stored row and result files up to the current format, numbers untouched.

``python docs/results/migrate_rows.py [FOLDER ...]`` (default: ``docs/results``) rewrites, under
each folder:

* every row file of row schema 1 (``<name>/rows/*.json``): drops ``"fused_step": false`` from its
  identity's training config (the field of a Pallas GPU step, removed from ``TrainConfig``; every
  row stored while it existed says ``false``), recomputes the fingerprint from the identity, sets
  ``row_schema_version`` 2 and adds the file's ``"sha256"`` (``experiments.results.checksum``);
* every experiment result file (``<name>.json`` with ``schema_version`` and ``conditions``)
  without a ``"sha256"``: adds it.

A row's ``entry`` (every number it holds, and its record of the training config as it ran) is
not changed: the script checks that each rewritten file holds the same entry, byte for byte as
JSON, and that nothing but the fields above changed. A row whose stored fingerprint does not match
its own identity, or that ran the removed step (``fused_step`` true), is left as it is and
named. Files already current are skipped, so running it twice changes nothing. The files land
atomically (``atmom._io``).
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

from atmom._io import atomic_write_bytes  # noqa: E402
from experiments import results  # noqa: E402


def migrate_row(stored: dict) -> dict:
    """The row schema 2 form of a row schema 1 file's content (``ValueError`` if it cannot be)."""
    if stored["fingerprint"] != results.fingerprint(stored["identity"]):
        raise ValueError("its fingerprint does not match its identity")
    identity = copy.deepcopy(stored["identity"])
    if identity["train"].pop("fused_step", False) is not False:
        raise ValueError("it ran the removed Pallas step (fused_step true)")
    out = {"row_schema_version": results.ROW_SCHEMA_VERSION,
           "fingerprint": results.fingerprint(identity), "identity": identity,
           "entry": stored["entry"]}
    return json.loads(results.sealed(out))


def migrate_file(path: str) -> str | None:
    """Rewrite ``path`` if it needs it; what was done, or None (nothing to do)."""
    with open(path, "rb") as f:
        raw = f.read()
    stored = json.loads(raw)
    if not isinstance(stored, dict):
        return None
    if stored.get("row_schema_version") == 1:
        new = migrate_row(stored)
        what = "row: identity without fused_step, fingerprint, sha256"
    elif "schema_version" in stored and "conditions" in stored and "sha256" not in stored:
        new = json.loads(results.sealed(stored))
        what = "result: sha256"
    else:
        return None
    # Nothing but the migrated fields changed.
    kept = {k: v for k, v in stored.items()
            if k not in ("row_schema_version", "fingerprint", "identity")}
    assert {k: v for k, v in new.items() if k in kept} == kept, path
    assert results.to_json(new.get("entry")) == results.to_json(stored.get("entry")), path
    # The rest of the file keeps its bytes: the current writer formats it alike (some files were
    # committed with a final newline, which stays).
    end = b"\n" if raw.endswith(b"}\n") else b""
    assert results.to_json(stored) + end == raw, f"{path}: not in the writer's format"
    atomic_write_bytes(path, results.to_json(new) + end)
    return what


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folders", nargs="*", default=[os.path.join(ROOT, "docs", "results")])
    args = p.parse_args(argv)
    done, refused = {}, []
    for folder in args.folders:
        for path in sorted(glob.glob(os.path.join(glob.escape(folder), "**", "*.json"),
                                     recursive=True)):
            try:
                what = migrate_file(path)
            except ValueError as err:
                refused.append(f"{path}: {err}")
                continue
            if what:
                done[what] = done.get(what, 0) + 1
    for what, n in sorted(done.items()):
        print(f"{n} files migrated ({what})")
    for line in refused:
        print(f"left as it is: {line}", file=sys.stderr)
    return 1 if refused else 0


if __name__ == "__main__":
    raise SystemExit(main())
