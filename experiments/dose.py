"""The dose-response experiments: a fixed expert set, amateur pairs at a controlled share and skill.

Not the paper's design (its figures vary the number of amateur *episodes* at one, unknown, amateur
quality); an exploratory experiment, with no claims. Per task a fixed set of expert episodes
(:data:`N_EXPERT`: the first 15 qbchain, 10 D'Claw training-expert episodes) is mixed with amateur
pairs so that they make up :data:`SHARES` of the training pairs, from datasets whose amateurs
operate at the severities :data:`SKILLS`, plus the expert-only mix (share 0, the same for every
skill: the expert episodes of a seed do not depend on the amateurs' skill).

*Skill* is ``envs.demos.GeneratorConfig.skill`` (``envs.operators.amateur.AmateurConfig.skill``),
the amateur operator's one severity knob: 0 acts like the expert, 1 is very poor; it scales every
deviation burst's start rate linearly, the burst magnitudes by ``(1 + skill) / 2`` and the
probability of a botched first grasp linearly. The three levels are used as they are (0.5 is the
default of every other experiment's dataset).

How a share is met, exactly and without randomness beyond the data seed (:func:`meet_share`):
with ``E`` expert pairs and share ``p`` the mix takes ``A = round(p E / (1 - p))`` amateur pairs:
whole amateur episodes in index order while they fit, then ``A`` minus those from the next
episode, its pairs drawn without replacement by the dataset's seed. The realised share
``A / (A + E)`` is within ``1 / (2 (A + E))`` of ``p`` (the rounding of one pair).

``python -m experiments.dose DIR/<task>_dose.json [--reference ROW]`` prints every row against
the reference row (default Adam) on the same mix, paired by seed (:func:`against`).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from atmom.cli import report_main
from experiments.claims import per_model
from experiments.config import Mix, condition_key

SHARES = (0.25, 0.5, 0.75)
SKILLS = (0.25, 0.5, 1.0)
N_EXPERT = {"qbchain": 15, "dclaw": 10}
# Amateur episodes in each dose dataset: enough for the largest share at the mildest skill (whose
# episodes are the shortest) with a margin. qbchain, measured on seed 0: 15 experts give 285
# pairs, 75 % needs 855 amateur pairs, 50 skill-0.25 episodes have 1069. D'Claw, estimated from
# the paper-size dataset (skill 0.5): 10 experts ~406 pairs, 75 % needs ~1218, amateur episodes
# ~50 pairs, so ~25 episodes; a pool too small stops with a one-line error naming the mix.
N_AMATEUR_POOL = {"qbchain": 50, "dclaw": 40}


def mixes(task: str, skills=SKILLS) -> tuple[Mix, ...]:
    """The expert-only mix, then every skill's shares (skill-major)."""
    n, pool = N_EXPERT[task], N_AMATEUR_POOL[task]
    return (Mix(n, 0),
            *(Mix(n, pool, amateur_share=share, skill=float(skill))
              for skill in skills for share in SHARES))


def is_dose(mix_list) -> bool:
    return any(m.amateur_share is not None for m in mix_list)


def amateur_pair_target(n_expert_pairs: int, share: float) -> int:
    """Amateur pairs that make ``share`` of the training pairs beside ``n_expert_pairs``."""
    return int(round(share * n_expert_pairs / (1.0 - share)))


def keep_mask(is_amateur: np.ndarray, episode_index: np.ndarray, target: int,
              seed: int) -> np.ndarray:
    """The pairs to keep: every expert pair and ``target`` amateur pairs, whole amateur episodes
    in index order, the last one cut to the count by ``seed``."""
    is_amateur = np.asarray(is_amateur, bool)
    episode_index = np.asarray(episode_index)
    keep = ~is_amateur
    have = int(is_amateur.sum())
    if target > have:
        raise ValueError(f"the share needs {target} amateur pairs, the mix's amateur episodes "
                         f"have {have}; generate more amateur episodes (dataset n_amateur)")
    taken = 0
    for ep in np.unique(episode_index[is_amateur]):  # sorted: index order
        if taken == target:
            break
        where = np.flatnonzero(is_amateur & (episode_index == ep))
        take = min(where.size, target - taken)
        if take < where.size:
            where = np.sort(np.random.default_rng(seed).choice(where, take, replace=False))
        keep[where] = True
        taken += take
    return keep


def meet_share(data, share: float, seed: int):
    """``data`` (an ``atmom.bc.data.TrainingMix``) with its amateur pairs cut to ``share``."""
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom.bc.data import select_pairs

    n_expert_pairs = int((~np.asarray(data.is_amateur, bool)).sum())
    target = amateur_pair_target(n_expert_pairs, share)
    return select_pairs(data, keep_mask(data.is_amateur, data.episode_index, target, seed))


def drop_flagged(data):
    """``data`` without its deviation-flagged pairs (the oracle row's training set)."""
    # JAX: 2.6 s on a 2-core CPU; this module imports without it
    from atmom.bc.data import select_pairs

    return select_pairs(data, ~np.asarray(data.deviation, bool))


def _mean_ci(values) -> tuple[float, float, float] | None:
    """Mean and a normal 95 % interval of the mean (``1.96 SD / sqrt(n)``) of finite values."""
    x = np.asarray([v for v in values if v is not None], float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else 0.0
    return float(x.mean()), float(x.mean() - half), float(x.mean() + half)


def panels(mix_list, rows, conditions: dict[str, dict]) -> dict:
    """The dose figure's numbers: per skill level (panel) and row (line), the points
    ``(share, mean, low, high)`` of success (bootstrap 95 % over models) and of the best
    validation NLL (mean over models, normal 95 %). The expert-only mix is share 0 of every
    panel."""
    skills = sorted({m.skill for m in mix_list if m.amateur_share is not None})
    base = [m for m in mix_list if m.amateur_share is None and m.n_amateur == 0]
    out = {}
    for skill in skills:
        chosen = [(0.0, m) for m in base] + [
            (m.amateur_share, m) for m in mix_list
            if m.amateur_share is not None and m.skill == skill]
        per_row = {}
        for row in rows:
            succ, nll = [], []
            for share, m in chosen:
                c = conditions.get(condition_key(m.label, row))
                if c is None:
                    continue
                s = c["success"]
                succ.append((share, s["rate"], *s["bootstrap_95"]))
                ci = _mean_ci(c["val_nll"]["best"])
                if ci is not None:
                    nll.append((share, *ci))
            per_row[row] = {"success": succ, "val_nll": nll}
        out[skill] = per_row
    return out


def against(payload: dict, reference: str = "adam") -> list[dict]:
    """Every other row's paired difference from ``reference`` on the same mix of a dose result
    (``<out>/<task>_dose.json``): success in points (row - reference, 95 % BCa over the seeds
    both trained) and best validation NLL (row - reference: negative = the row fits the held-out
    expert pairs better). Exploratory: no verdicts and no multiple-comparison correction."""
    # JAX and scipy.stats: 3.5 s on a 2-core CPU; this module imports without them
    from atmom.bc.stats import paired_comparison

    mixes = payload.get("config", {}).get("mixes", [])
    if not any(m.get("amateur_share") is not None for m in mixes):
        raise ValueError(f"{payload.get('name', 'the file')} is not a dose-response result "
                         "(no mix has an amateur share)")
    conds = {c["key"]: c for c in payload["conditions"]}
    rows = list(dict.fromkeys(c["key"].split("/", 1)[1] for c in payload["conditions"]))
    if reference not in rows:
        raise ValueError(f"no row {reference!r} in {payload.get('name', 'the file')}; rows: "
                         f"{', '.join(rows)}")
    out = []
    for m in mixes:
        ref = conds.get(condition_key(m["label"], reference))
        if ref is None:
            continue
        for row in rows:
            c = conds.get(condition_key(m["label"], row))
            if row == reference or c is None:
                continue
            record = {"mix": m["label"], "share": m.get("amateur_share") or 0.0,
                      "skill": m.get("skill"), "row": row, "label": c["optimizer_label"]}
            for metric, sign in (("success", 100.0), ("val_nll", -1.0)):
                a, b = per_model(c, metric), per_model(ref, metric)
                n = min(a.size, b.size)
                ok = np.isfinite(a[:n]) & np.isfinite(b[:n])
                comp = (paired_comparison(a[:n][ok], b[:n][ok]) if ok.sum() >= 2 else None)
                record[metric] = None if comp is None else {
                    "point": sign * comp.point, "ci": sorted((sign * comp.low, sign * comp.high)),
                    "n": comp.n}
            out.append(record)
    return out


def format_against(records: list[dict], reference_label: str) -> str:
    """:func:`against`'s records as a markdown table."""
    def ci(c, digits):
        if c is None:
            return "n/a"
        return f"{c['point']:+.{digits}f} ({c['ci'][0]:+.{digits}f}, {c['ci'][1]:+.{digits}f})"

    out = [f"| skill | amateur share | row | success − {reference_label} (points) | "
           f"best val NLL − {reference_label} |", "|---|---|---|---|---|"]
    for r in records:
        skill = "–" if r["skill"] is None else f"{r['skill']:g}"
        out.append(f"| {skill} | {100 * r['share']:.0f} % | {r['label']} | "
                   f"{ci(r['success'], 1)} | {ci(r['val_nll'], 2)} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.dose",
        description="Each row of a dose-response result against a reference row, paired by seed.")
    p.add_argument("result", help="a dose experiment's result file, e.g. DIR/qbchain_dose.json")
    p.add_argument("--reference", default="adam", help="the row to compare with (default: adam)")
    return report_main(p, argv, lambda args: _main(p, args))


def _main(p, args) -> int:

    try:
        with open(args.result) as f:
            payload = json.load(f)
    except (OSError, ValueError) as e:
        p.error(f"cannot read {args.result}: {e}")
    if not isinstance(payload, dict) or "conditions" not in payload:
        p.error(f"{args.result} is not an experiment's result file (no conditions)")
    try:
        records = against(payload, args.reference)
    except ValueError as e:
        p.error(str(e))
    except (KeyError, TypeError, AttributeError) as e:
        p.error(f"{args.result} is not a readable experiment result ({type(e).__name__}: {e})")
    label = next((c["optimizer_label"] for c in payload["conditions"]
                  if c["key"].split("/", 1)[1] == args.reference), args.reference)
    print(f"{payload['name']}: each row against {label} on the same mix (paired by seed; 95 % BCa; "
          "exploratory, no correction)\n")
    print(format_against(records, label))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
