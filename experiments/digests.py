"""Data pinned by content: a study's dataset manifest, and the check that no claim compares arms
trained on different data.

A study's datasets live in ``<out>/datasets/``; ``MANIFEST.json`` there maps each file name to the
SHA-256 of its bytes, its generator config and the digest (``atmom.bc.data.TrainingMix.digest``)
of every mix a row trained on, keyed ``<mix label>`` (``<mix label>|<row data>`` for a row that
sees other pairs, e.g. the oracle's). An entry is written when the file is first made (or first
read, for a folder from before manifests); from then on every run, on any machine, reads the file
only if its bytes hash to the entry's (:func:`load_dataset`), so a dataset regenerated elsewhere,
whose bytes depend on the machine's XLA settings, is refused instead of silently trained on.

``python -m experiments.digests DIR`` checks a result folder (:func:`check_folder`): every row
file's training pairs against those its dataset file gives today (by digest; a row from before
digests only by its pair count), and every claim of ``DIR/<experiment>.json`` for arms trained on
different data. It prints one line per problem and a verdict, and exits 1 if it found any.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from collections.abc import Callable, Sequence

from atmom._io import atomic_write_text, file_sha256
from atmom.cli import report_main
from experiments import training
from experiments.config import Mix

MANIFEST = "MANIFEST.json"
MANIFEST_VERSION = 1


def read_manifest(folder: str) -> dict:
    """The manifest's ``files`` mapping of ``folder`` (empty when it has none)."""
    path = os.path.join(folder, MANIFEST)
    if not os.path.exists(path):
        return {}
    try:
        with open(path) as f:
            payload = json.load(f)
        return dict(payload["files"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a readable dataset manifest ({err})") from None


def _write_manifest(folder: str, files: dict) -> None:
    atomic_write_text(os.path.join(folder, MANIFEST), json.dumps(
        {"manifest_version": MANIFEST_VERSION, "files": files}, indent=1, sort_keys=True) + "\n")


def _generator_dict(generator) -> dict:
    return json.loads(json.dumps(generator.to_dict()))


def load_dataset(path: str, generator, load_or_generate: Callable[[], object]):
    """The dataset at ``path`` (``generator``'s), pinned by the folder's manifest.

    Without an entry, ``load_or_generate()`` reads or makes the file and its entry is written.
    With one, the file (made by ``load_or_generate()`` if missing) must hash to the entry's
    SHA-256 and be of the entry's generator, else a one-line ``ValueError``; a pinned file is
    never regenerated in place."""
    # h5py (the [bc] extra) and envs (MuJoCo, Brax: 5.3 s beyond JAX on a 2-core CPU): not at
    # import
    from atmom.bc import data as atdata
    from envs import demos

    folder, name = os.path.split(path)
    entry = read_manifest(folder).get(name)
    if entry is None:
        ds = load_or_generate()
        files = read_manifest(folder)
        files[name] = {"sha256": file_sha256(path), "generator": _generator_dict(generator),
                       "mixes": {}}
        _write_manifest(folder, files)
        return ds
    if entry.get("generator") != _generator_dict(generator):
        raise ValueError(f"{path}: the manifest records it for another generator config")
    made = not os.path.exists(path)
    ds = load_or_generate() if made else None
    sha = file_sha256(path)
    if sha != entry.get("sha256"):
        how = " was regenerated here and" if made else ""
        raise ValueError(f"{path}{how} differs from the study's manifest (sha256 {sha[:16]}, "
                         f"manifest {str(entry.get('sha256'))[:16]}): copy the study's datasets "
                         "folder instead of regenerating it")
    if ds is None:
        ds = demos.check_current(atdata.read(path, task=generator.task), path)
    return ds


def pin_mix(path: str, key: str, digest: str) -> None:
    """Record (first use) or check (later uses) the digest of mix ``key`` of the dataset file
    ``path`` in its folder's manifest; a differing digest is a one-line ``ValueError``."""
    folder, name = os.path.split(path)
    files = read_manifest(folder)
    entry = files.get(name)
    if entry is None:
        return  # a dataset read without the manifest (a tool's own folder)
    have = entry.setdefault("mixes", {}).get(key)
    if have == digest:
        return
    if have is not None:
        raise ValueError(f"{path}: mix {key} gives digest {digest} today, the manifest records "
                         f"{have}")
    entry["mixes"][key] = digest
    _write_manifest(folder, files)


def mix_key(label: str, data_filter: str = "all") -> str:
    return label if data_filter == "all" else f"{label}|{data_filter}"


# ------------------------------------------------------------------------- checking a folder


def _row_files(out: str) -> list[str]:
    return sorted(glob.glob(os.path.join(glob.escape(out), "*", "rows", "*.json")))


def _today(out: str, identity: dict, entry: dict, cache: dict):
    """``(dataset file name, TrainingMix)`` the row's mix is today, from ``out/datasets``."""
    # h5py (the [bc] extra) and envs (MuJoCo, Brax: 5.3 s beyond JAX on a 2-core CPU): not at
    # import
    from atmom.bc import data as atdata
    from envs.demos import GeneratorConfig

    generator = GeneratorConfig(**identity["dataset"])
    name = training.dataset_filename(generator)
    mix = Mix(entry["n_expert"], entry["n_amateur"], entry.get("amateur_share"),
              entry.get("skill"), entry.get("glitch"))
    key = (name, mix, identity["row"].get("data", "all"))
    if key not in cache:
        path = os.path.join(out, "datasets", name)
        ds = atdata.read(path, task=generator.task)
        cache[key] = training.row_mix(ds, mix, generator.seed, key[2])
    return name, cache[key]


def _arm(identity: dict) -> tuple[str, str, int]:
    return identity["mix"], identity["row"]["key"], identity["dataset"]["seed"]


def check_folder(out: str) -> tuple[list[str], str]:
    """``(problems, verdict)`` of the result folder ``out`` (module docstring)."""
    problems, rows, cache = [], {}, {}
    folder = os.path.join(out, "datasets")
    manifest = read_manifest(folder)
    for name, entry in sorted(manifest.items()):
        path = os.path.join(folder, name)
        if not os.path.exists(path) or file_sha256(path) != entry.get("sha256"):
            problems.append(f"datasets/{name}: missing or differs from the manifest's sha256")
    files = _row_files(out)
    bad_rows = 0
    for path in files:
        rel = os.path.relpath(path, out)
        try:
            with open(path) as f:
                stored = json.load(f)
            identity, entry = stored["identity"], stored["entry"]
            name, today = _today(out, identity, entry, cache)
        except (OSError, ValueError, KeyError, TypeError) as err:
            problems.append(f"{rel}: cannot be checked ({type(err).__name__}: {err})")
            bad_rows += 1
            continue
        digest = identity.get("digest")
        # A row from before digests: its untiled pair count is what it recorded of its data.
        same = digest == today.digest if digest else entry.get("n_pairs") == today.num_pairs
        experiment = rel.split(os.sep)[0]
        rows.setdefault((experiment, *_arm(identity)), []).append(
            (rel, digest or f"{entry.get('n_pairs')} pairs", same))
        if not same:
            bad_rows += 1
            was = (f"digest {digest}" if digest
                   else f"{entry.get('n_pairs')} pairs (no digest recorded)")
            problems.append(f"{rel}: trained on {was}; datasets/{name} gives {identity['mix']} "
                            f"{today.num_pairs} pairs, digest {today.digest}")
    claims, bad = 0, {"different": 0, "stale": 0}
    for result in sorted(glob.glob(os.path.join(glob.escape(out), "*.json"))):
        experiment = os.path.basename(result)[:-5]
        try:
            with open(result) as f:
                judged = json.load(f).get("claims", [])
        except (OSError, ValueError, AttributeError):
            continue
        for j in judged:
            keys = [k for k in (j.get("a"), j.get("b")) if k]
            arms = [(experiment, *k.split("/", 1)) for k in keys]
            chunks = {a: [c for (e, m, r, _), cs in rows.items() if (e, m, r) == a for c in cs]
                      for a in arms}
            if not all(chunks.values()):
                continue
            claims += 1
            found = _claim_problem(arms, rows)
            if found:
                bad[found[0]] += 1
                problems.append(f"{experiment}: claim {j.get('text')!r}: {found[1]}")
    verdict = (f"{out}: {bad_rows} of {len(files)} row files differ from the data in "
               f"{os.path.join(out, 'datasets')} today; {bad['different']} of {claims} claims "
               f"compare arms trained on different data, {bad['stale']} more compare arms that "
               "agree with each other but not with the datasets today")
    return problems, verdict


def _claim_problem(arms: Sequence[tuple], rows: dict) -> tuple[str, str] | None:
    """``("different", why)`` when a claim's arms (or an arm's chunks) were trained on different
    data on some replicate, ``("stale", why)`` when they agree with each other but not with the
    datasets today, else None."""
    stale = None
    for d in sorted({d for (e, m, r, d) in rows if (e, m, r) in arms}):
        per_arm = {a: rows.get((*a, d), []) for a in arms}
        chunks = [c for cs in per_arm.values() for c in cs]
        seen = {a: sorted({c[1] for c in cs}) for a, cs in per_arm.items()}
        one_mix = len({a[1] for a in arms}) == 1
        if (one_mix and len({x for v in seen.values() for x in v}) > 1) or len(
                {c[2] for c in chunks}) > 1:
            return "different", (f"dataset seed {d}: its arms trained on different data ("
                                 + "; ".join(f"{a[1]}/{a[2]}: {', '.join(seen[a])}"
                                             for a in arms) + ")")
        if stale is None and not chunks[0][2]:
            stale = "stale", (f"dataset seed {d}: every chunk of its arms differs from the "
                              f"datasets today (e.g. {chunks[0][0]})")
    return stale


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.digests",
        description="Check that every row of a result folder trained on the data its datasets "
                    "give today, and that no claim compares arms trained on different data.")
    p.add_argument("out", help="a result folder (with datasets/ and <experiment>/rows/)")
    return report_main(p, argv, lambda args: _main(p, args))


def _main(p, args) -> int:
    if not os.path.isdir(os.path.join(args.out, "datasets")):
        p.error(f"{args.out} has no datasets/ folder")
    problems, verdict = check_folder(args.out)
    for line in problems:
        print(line)
    print(verdict)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
