"""The command line as a user runs it (tiny budgets)."""
from __future__ import annotations

import json

import pytest

from torchrl_nsd.cli import main


@pytest.mark.slow
def test_detect_writes_log_result_and_plot(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["detect", "--iterations", "8", "--onset", "4", "--activation", "0", "--num-envs", "8",
               "--horizon", "20", "--num-resamples", "50", "--no-progress", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "outcome:" in text
    res = json.loads((out / "result.json").read_text())
    assert len(res["returns"]) == 8
    assert (out / "returns.png").stat().st_size > 1000
    header = (out / "log.csv").read_text().splitlines()[0]
    assert "mean_return" in header and "drift" in header and "m" in header.split(",")


def test_tables_small(capsys):
    assert main(["tables", "--repetitions", "1", "--tests", "2", "--num-resamples", "10"]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "Table 2" in out


def test_bad_flag_is_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        main(["detect", "--iterations", "0", "--out", "/tmp/never"])
    assert "iterations" in capsys.readouterr().err
