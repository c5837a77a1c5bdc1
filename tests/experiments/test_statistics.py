"""The experiment tables' intervals: Student t at the sample's own degrees of freedom, per episode, across seeds."""

import numpy as np
import pytest

from lerobot_temporalflow.experiments.statistics import (
    across_seeds,
    format_interval,
    per_episode_interval,
    t_interval,
    t_quantile,
)

# t_{0.975, dof} from printed tables (not from the code under test)
TABLE = {1: 12.706, 2: 4.303, 9: 2.262, 23: 2.069, 100: 1.984}


@pytest.mark.parametrize("dof, t", sorted(TABLE.items()))
def test_t_quantile_is_students_at_every_size(dof, t):
    assert t_quantile(dof) == pytest.approx(t, abs=5e-4)


def test_24_episodes_use_23_degrees_of_freedom_not_the_normal_quantile():
    rng = np.random.default_rng(0)
    v = rng.normal(size=24)
    mean, half = t_interval(v)
    assert mean == pytest.approx(v.mean())
    assert half == pytest.approx(2.0687 * v.std(ddof=1) / np.sqrt(24), rel=1e-4)
    assert half > 1.96 * v.std(ddof=1) / np.sqrt(24) * 1.05  # 5.5 % wider than the normal approximation


def test_t_interval_exact_small_sample():
    mean, half = t_interval([1.0, 2.0, 3.0])  # sd 1
    assert mean == 2.0
    assert half == pytest.approx(4.3027 / np.sqrt(3), rel=1e-4)
    with pytest.raises(ValueError, match="at least two values, got 1"):
        t_interval([1.0])


def test_per_episode_interval_averages_each_episode_first():
    values = [1.0, 3.0, 100.0, 5.0, 7.0, 2.0]
    episodes = [0, 0, 0, 1, 1, 2]
    include = [True, True, False, True, True, True]  # episode means 2, 6, 2; frame 2 left out
    mean, half = per_episode_interval(values, episodes, include)
    assert mean == pytest.approx(10 / 3)
    assert half == pytest.approx(t_interval([2.0, 6.0, 2.0])[1])
    with pytest.raises(ValueError, match="values 6, episodes 5"):
        per_episode_interval(values, episodes[:5], None)


def test_across_seeds_needs_two_seeds():
    assert across_seeds({0: (0.1, 0.01)}) is None
    mean, half = across_seeds({0: (0.3, 0.0), 1: (-0.1, 0.0)})
    assert mean == pytest.approx(0.1) and half == pytest.approx(12.7062 * np.std([0.3, -0.1], ddof=1) / np.sqrt(2))


def test_format_interval_cells():
    assert format_interval([]) == "–"
    assert format_interval([0.5]) == "0.5000"
    assert format_interval([0.5], signed=True) == "+0.5000"
    m, h = t_interval([1.0, 2.0, 3.0])
    assert format_interval([1.0, 2.0, 3.0], digits=2) == f"{m:.2f} ± {h:.2f}"
