"""Benchmarks, profilers and figure scripts, apart from the library (run from the repository root).

- ``python -m tools.train_bench``: training throughput, TRFP beside Stable-Baselines3 SAC;
- ``python -m tools.profile_update``: where one TRFP update spends its time;
- ``python -m tools.serve_bench``: the service's latency and throughput beside a bare echo;
- ``python -m tools.multigoal_figure``: the MultiGoal-v0 trajectories figure.
"""
