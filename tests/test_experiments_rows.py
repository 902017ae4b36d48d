"""The experiments' row table (experiments/rows.py): keys, optimizers, kwargs, labels."""

from __future__ import annotations

import pytest

from experiments import rows


def test_paper_rows():
    assert tuple(rows.PAPER_ROWS) == ("adam", "t_adam", "at_adam_0.9", "at_adam_0.999")
    cfg = rows.train_config(rows.PAPER_ROWS["at_adam_0.999"], num_steps=1000)
    assert cfg.optimizer == "at_adam" and cfg.optimizer_kwargs["dof_decay"] == 0.999
    assert cfg.num_steps == 1000 and cfg.learning_rate == rows.DEFAULT_LEARNING_RATE
    assert rows.train_config(rows.PAPER_ROWS["t_adam"]).optimizer_kwargs["k_dof"] == 1.0
    assert rows.label("at_adam_0.9") == "At-Adam λ=0.9"


def test_default_learning_rate_is_train_configs():
    from atmom.bc.train import TrainConfig

    assert rows.DEFAULT_LEARNING_RATE == TrainConfig().learning_rate
    assert rows.train_config(rows.get("adam"), learning_rate=3e-4).learning_rate == 3e-4


def test_every_row_builds_and_is_labelled_once():
    assert not set(rows.EXTRA_ROWS) & set(rows.PAPER_ROWS)
    assert "adaterm" in rows.EXTRA_ROWS
    for key, row in {**rows.PAPER_ROWS, **rows.EXTRA_ROWS}.items():
        assert row.key == key and rows.get(key) is row
        cfg = rows.train_config(row, num_steps=1000)
        assert cfg.optimizer == row.optimizer and dict(cfg.optimizer_kwargs) == dict(row.kwargs)
    labels = [r.label for r in (*rows.PAPER_ROWS.values(), *rows.EXTRA_ROWS.values(), rows.BCND)]
    assert len(set(labels)) == len(labels)
    assert rows.get("sgd").optimizer == "sgd" and rows.label("t_sgd") == "t_sgd"
    assert rows.get("bcnd").method == "bcnd" and rows.label("bcnd") == "BCND (Adam)"
    assert len(set(rows.row_names())) == len(rows.row_names())
    with pytest.raises(ValueError, match="unknown row 'lion'; known: adam"):
        rows.get("lion")
    with pytest.raises(ValueError, match="unknown method"):
        rows.Row("x", "adam", {}, "x", method="dagger")
