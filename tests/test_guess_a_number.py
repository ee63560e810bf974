"""Tables 1 and 2 on the Guess a Number task (reduced budgets)."""
from __future__ import annotations

import csv
import math

import pytest
import torch

from torchrl_nsd.cli import main
from torchrl_nsd.experiments.guess_a_number import (
    PAPER_TABLE1,
    PAPER_TABLE2,
    GuessANumber,
    estimate_type_i_error,
    format_size_versus_n,
    format_table1,
    reproduce_table1,
    size_versus_n,
    write_size_versus_n,
)


def test_reward_is_the_papers_example():
    task = GuessANumber()
    a = torch.tensor([-4.0, 0.0, 6.0])
    want = torch.exp(-((a + 4) ** 2) / 20) / (10 * math.sqrt(2 * math.pi))
    torch.testing.assert_close(task.reward(a), want.double())


def test_optimal_row_matches_notes_oracle():
    res = estimate_type_i_error(num_tests=10, num_repetitions=2, num_resamples=50,
                                generator=torch.Generator().manual_seed(0))
    assert res.target[0] == pytest.approx(-0.3487, abs=1e-3)
    assert res.target[1] == pytest.approx(4.8461, abs=1e-3)
    assert res.objective == pytest.approx(3.9533, abs=1e-3)


@pytest.mark.parametrize("row", range(4))
def test_table2_objectives_match_paper_where_the_paper_optimum_is_reached(row):
    old, _, _, paper_obj = PAPER_TABLE2[row]
    res = estimate_type_i_error(old, (-1.0, 4.0), None, num_tests=2, num_repetitions=1, num_resamples=10)
    assert res.objective == pytest.approx(paper_obj, rel=2e-3)


def test_table1_fixed_targets_objectives():
    # objective of Eq. 9 for the paper's hand-picked π_μ = N(8, 2): 31.96
    res = estimate_type_i_error(target=(8.0, 2.0), num_tests=2, num_repetitions=1, num_resamples=10)
    assert res.objective == pytest.approx(31.96, rel=1e-3)


@pytest.mark.slow
def test_optimal_pi_mu_keeps_type_i_error_near_alpha():
    """Reduced Table 1, first row: 1 200 tests under H0 at α = 0.05."""
    torch.set_num_threads(1)
    res = estimate_type_i_error(num_tests=100, num_repetitions=12, num_resamples=300,
                                generator=torch.Generator().manual_seed(1))
    se = math.sqrt(0.05 * 0.95 / 1200)
    assert abs(res.mean - 0.05) < 4 * se + 0.01  # skewed IS returns: allow a small excess
    assert 0.005 < res.std < 0.05  # binomial spread of 100 tests is 0.022


def test_table_formatting_lists_paper_values():
    g = torch.Generator().manual_seed(0)
    results = reproduce_table1(generator=g, num_tests=5, num_repetitions=2, num_resamples=20)
    text = format_table1(results)
    assert text.count("\n") == 1 + len(PAPER_TABLE1)
    assert "0.1687" in text and "128237.5" in text


def test_bad_input():
    with pytest.raises(ValueError, match="alpha"):
        estimate_type_i_error(alpha=0.0)
    with pytest.raises(ValueError, match="num_samples"):
        estimate_type_i_error(num_samples=1)
    with pytest.raises(ValueError, match="standard deviation"):
        estimate_type_i_error(target=(0.0, -1.0))


# --- size of the test against the batch size N ------------------------------------------------


def test_expected_reward_is_the_monte_carlo_mean():
    task = GuessANumber()
    g = torch.Generator().manual_seed(3)
    for loc, scale in [(-0.3487, 4.8461), (9.568, 2.878), (22.0, 1.6)]:
        a = loc + scale * torch.randn(400_000, generator=g, dtype=torch.float64)
        r = task.reward(a)
        se = float(r.std()) / math.sqrt(a.numel())
        assert abs(float(r.mean()) - task.expected_reward((loc, scale))) < 4 * se


def test_size_versus_n_shape_and_seeding():
    rows = [(1.0, 13.0), (50.0, 13.0)]
    pts = size_versus_n([10, 30], rows, num_tests=lambda n: 40 // (n // 10), num_resamples=30)
    assert [(p.behaviour_old, p.num_samples, p.num_tests) for p in pts] == [
        (rows[0], 10, 40), (rows[0], 30, 13), (rows[1], 10, 40), (rows[1], 30, 13)]
    assert [p.paper for p in pts] == [0.0478, 0.0478, 0.0087, 0.0087]
    for p in pts:
        assert 0 <= p.rejections <= p.num_tests and p.size == p.rejections / p.num_tests
        assert p.standard_error == pytest.approx(math.sqrt(p.size * (1 - p.size) / p.num_tests))
        z = (p.size - p.paper) / math.sqrt(p.paper * (1 - p.paper) / p.num_tests)
        assert p.z_versus_paper == pytest.approx(z) and p.matches_paper == (abs(z) <= 2)
    # one seeded stream per (row, N): a point does not depend on what else is measured
    alone = size_versus_n([30], rows[1:], num_tests=13, num_resamples=30)
    assert alone == pts[3:]
    text = format_size_versus_n(pts)
    assert "| N(50, 13) | 586.9 | 0.0087 |" in text and "N = 30: 13" in text


def test_size_versus_n_close_policies_keep_the_size_at_alpha():
    """Independent oracle: π_{θ_{i−k}} = N(1, 13) is close to π_{θ_i} = N(−1, 4) (Eq. 9 = 3.1), so at a
    moderate N both IS estimates are near-Gaussian and the bootstrap test has its nominal size."""
    (p,) = size_versus_n([100], [(1.0, 13.0)], num_tests=1000, num_resamples=400, seed=2)
    se = math.sqrt(0.05 * 0.95 / p.num_tests)
    assert abs(p.size - 0.05) < 3 * se
    assert p.old_median_ratio == pytest.approx(1.0, abs=0.1) and p.new_median_ratio == pytest.approx(1.0, abs=0.1)


def test_size_versus_n_distant_batch_estimates_nearly_zero():
    """The README's mechanism: at N = 30 the N(50, 13) batch almost never samples where π_μ puts its
    mass, so its typical IS estimate is ≈ 0 and the test rejects with that batch the smaller one."""
    (p,) = size_versus_n([30], [(50.0, 13.0)], num_tests=100, num_resamples=100)
    assert p.old_median_ratio < 1e-3 < 0.5 < p.new_median_ratio
    assert p.size > 0.5 and p.old_below_new == 1.0


def test_write_size_versus_n_keeps_the_hand_written_part(tmp_path):
    pytest.importorskip("matplotlib")
    pts = size_versus_n([10], [(1.0, 13.0)], num_tests=5, num_resamples=20)
    files = write_size_versus_n(pts, tmp_path, note="first")
    md = files["md"].read_text()
    files["md"].write_text("# Summary\n\nhand-written\n\n" + md)
    files = write_size_versus_n(pts, tmp_path, note="second")
    md = files["md"].read_text()
    assert md.startswith("# Summary\n\nhand-written\n\n") and "second" in md and "first" not in md
    assert files["png"].stat().st_size > 0
    with files["csv"].open(newline="") as f:
        (row,) = csv.DictReader(f)
    assert row["behaviour_old"] == "N(1, 13)" and row["behaviour_new"] == "N(-1, 4)" and row["num_tests"] == "5"


def test_cli_size_vs_n_tiny_budget(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    argv = ["tables", "--size-vs-n", "--sizes", "10", "20", "--size-tests", "4", "--num-resamples", "10",
            "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "N = 10" in out and "N = 20" in out and "Tests per estimate: N = 10: 4, N = 20: 4." in out
    assert sorted(f.name for f in tmp_path.iterdir()) == ["size_vs_n.csv", "size_vs_n.md", "size_vs_n.png"]
    assert len((tmp_path / "size_vs_n.csv").read_text().splitlines()) == 1 + 2 * len(PAPER_TABLE2)
