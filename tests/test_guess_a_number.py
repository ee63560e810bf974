"""Tables 1 and 2 on the Guess a Number task (reduced budgets)."""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_nsd.experiments.guess_a_number import (
    PAPER_TABLE1,
    PAPER_TABLE2,
    GuessANumber,
    estimate_type_i_error,
    format_table1,
    reproduce_table1,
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
