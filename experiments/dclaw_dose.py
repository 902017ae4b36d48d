"""dclaw, dose-response (exploratory): amateur share of pairs x amateur skill, no claims.

The experiment is data: its spec in :mod:`experiments.specs` (mixes, rows, counts, claims).
``python -m experiments.dclaw_dose --preset quick|paper|decisive`` runs it.
"""

from __future__ import annotations

import sys

from experiments.specs import SPECS

SPEC = SPECS["dclaw_dose"]
NAME, TITLE = SPEC.name, SPEC.title
config = SPEC.config
claims = SPEC.claims_for
main = SPEC.main

if __name__ == "__main__":
    sys.exit(main())
