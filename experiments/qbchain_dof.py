"""qbchain, At-Adam's degrees of freedom: the median over seeds of every leaf's k (Fig. kdofs), on
the mixed and, as a control, the clean expert set.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.qbchain_dof --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

import sys

from experiments.specs import SPECS

SPEC = SPECS["qbchain_dof"]
NAME, TITLE = SPEC.name, SPEC.title
config = SPEC.config
claims = SPEC.claims_for
main = SPEC.main

if __name__ == "__main__":
    sys.exit(main())
