"""envs: MultiGoal-v0 against gymnasium's checker, and envs.summarize, the one evaluation summary
of trainer, offline evaluation, SAC and client."""

from __future__ import annotations

import numpy as np

from envs import Episode, make_env, summarize
from model_format import EvalResult


def test_the_summary_is_an_eval_result_with_the_known_numbers():
    episodes = [Episode(10.0, 1000, goal=2), Episode(20.0, 400, goal=-1), Episode(30.0, 1000, goal=2)]
    summary = summarize(episodes, steps=4, candidates=4, first_env_seed=100_000, time_limit=1000, count_goals=True)
    result = EvalResult(**summary)  # the card's type, field for field
    assert (result.steps, result.candidates, result.episodes, result.first_env_seed) == (4, 4, 3, 100_000)
    assert result.return_mean == 20.0 and abs(result.return_std - (200 / 3) ** 0.5) < 1e-12
    assert result.full_length == 2 / 3
    assert result.goals == {"0": 0, "1": 0, "2": 2, "3": 0, "none": 1}
    plain = summarize(episodes, steps=1, candidates=1, first_env_seed=7, time_limit=None, count_goals=False)
    assert plain["full_length"] is None and plain["goals"] is None


def test_multigoal_passes_gymnasiums_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = make_env("MultiGoal-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    # Walking straight to the goal at (5, 0) reaches it and ends the episode with the bonus.
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0]))
    assert terminated and info["goal"] == 0
