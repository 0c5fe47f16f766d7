"""The control bench's pure pieces: repeated steps combined into one row, the options' checks."""

from __future__ import annotations

import argparse

import pytest

from nodes.bench.control import add_arguments, combine_steps


def _step(settle, steady, measured):
    return {"load_kg": 0.0, "p_antg_kpa": 110.0, "gain": 1.0, "settle_s": settle,
            "steady_mm": steady, "steady_measured_mm": measured}


def test_one_step_is_its_own_row():
    s = _step(1.3, 1.8, 2.1)
    assert combine_steps([s]) == s


def test_repeated_steps_give_medians_and_keep_each_step():
    row = combine_steps([_step(1.2, 0.4, 0.9), _step(None, 2.4, 2.6), _step(1.4, 1.5, 1.9)])
    assert (row["load_kg"], row["p_antg_kpa"], row["gain"]) == (0.0, 110.0, 1.0)
    assert row["steady_mm"] == 1.5 and row["steady_measured_mm"] == 1.9
    assert row["settle_s"] == pytest.approx(1.3)              # the median of those that settled
    assert [s["steady_mm"] for s in row["steps"]] == [0.4, 2.4, 1.5]
    assert row["steps"][1]["settle_s"] is None
    # the paper shows its trial with the shortest settling time
    assert row["best"] == {"settle_s": 1.2, "steady_mm": 0.4, "steady_measured_mm": 0.9}


def test_a_case_where_most_steps_did_not_settle_did_not_settle():
    row = combine_steps([_step(None, 20.0, 20.0), _step(7.9, 5.0, 5.0), _step(None, 30.0, 30.0)])
    assert row["settle_s"] is None and row["steady_mm"] == 20.0
    assert row["best"]["settle_s"] == 7.9
    assert "best" not in combine_steps([_step(None, 20.0, 20.0), _step(None, 30.0, 30.0)])


def test_step_repeats_must_be_at_least_one():
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    assert ap.parse_args(["--step-repeats", "5"]).step_repeats == 5
    with pytest.raises(SystemExit):
        ap.parse_args(["--step-repeats", "0"])
