"""director/aggregate.py: the interquartile mean, the step bins and the bootstrap interval, against hand values."""

import numpy as np
import pytest

from director.aggregate import bin_runs, iqm, iqm_interval


def test_iqm_cuts_floor_of_a_quarter_from_each_end_of_the_sorted_values():
    # Sorted 0, 1, 2, 3, 10, 50: floor(6 / 4) = 1 cut from each end (scipy's trim_mean(x, 0.25), as rliable),
    # mean(1, 2, 3, 10) = 4; cutting two (rounding 1.5 up) would give mean(2, 3) = 2.5.
    assert iqm(np.array([10.0, 0, 3, 1, 50, 2])) == pytest.approx(4)


def test_iqm_of_a_matrix_sorts_and_cuts_along_the_given_axis():
    # Rows 0, 1, 2, 90 and 40, 10, 20, 30: the middle two of each are 1, 2 and 20, 30.
    rows = np.array([[0.0, 1, 2, 90], [40, 10, 20, 30]])
    np.testing.assert_allclose(iqm(rows), [1.5, 25])
    np.testing.assert_allclose(iqm(rows.T, axis=0), [1.5, 25])


def test_a_step_on_a_bin_edge_falls_in_the_bin_to_its_right_and_the_last_step_in_the_last_bin():
    # Steps up to 40 in 4 bins: edges 0, 10, 20, 30, 40; 10 and 20 open bins 1 and 2, 30 and 40 share bin 3.
    centres, per_run = bin_runs([(np.array([0.0, 10, 20, 30, 40]), np.array([1.0, 2, 3, 4, 5]))], bins=4)
    np.testing.assert_allclose(centres, [5, 15, 25, 35])
    np.testing.assert_allclose(per_run, [[1, 2, 3, 4.5]])


def test_the_interval_is_the_central_level_of_the_bootstrap_replicates():
    # Two runs 0 and 1, nothing cut: a replicate's IQM is 0 (a quarter of the time), 0.5 (half) or 1 (a quarter).
    # Level 0: both ends at the median replicate, 0.5; level 1: the smallest and the largest replicate, 0 and 1.
    runs = [np.array([0.0, 1.0])]
    assert iqm_interval(runs, np.random.default_rng(0), level=0.0) == pytest.approx((0.5, 0.5, 0.5))
    assert iqm_interval(runs, np.random.default_rng(0), level=1.0) == pytest.approx((0.5, 0.0, 1.0))


def test_each_bootstrap_replicate_is_an_interquartile_mean():
    # Runs 0, 0, 0, 100 (IQM 0). A replicate's IQM, the mean of the middle two of 4 sorted draws, is 100 when
    # 3 or 4 draws are the 100: 13/256 = 5% > 2.5% of the replicates, so the 95% interval reaches 100. The plain
    # mean of the draws would top out at 75 (3 draws of 100) in this share and reach 100 only in 1/256.
    middle, low, high = iqm_interval([np.array([0.0, 0, 0, 100])], np.random.default_rng(0))
    assert (middle, low, high) == (0, 0, 100)
