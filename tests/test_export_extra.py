"""Without the [minari] extra, the export fails in one line naming it (runs with or without it)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from atmom._extras import MissingExtraError
from atmom.bc import data, export


def test_export_without_minari_names_the_extra(tmp_path, monkeypatch, capsys):
    path = tmp_path / "toy.hdf5"
    ep = data.Episode(np.zeros((2, 3)), np.zeros((2, 1)), np.zeros(2, bool), True, "expert")
    data.write(path, [ep], {"task": "toy_task"})
    # A None entry makes `import minari` fail as if it were not installed.
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(MissingExtraError, match=r'needs minari, .*pip install "atmom\[minari\]"'):
        export.to_minari(path, "toy/x-v0", root=tmp_path / "m")
    assert export.main([str(path), "--minari", "toy/x-v0", "--root", str(tmp_path / "m")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: atmom.bc.export (Minari datasets) needs minari")
    assert "\n" not in err
    assert not (tmp_path / "m").exists()
