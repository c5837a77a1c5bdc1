"""Experiment runners: the simulator experiments driven through LeRobot's own CLIs (record, label, ``lerobot-train``,
``lerobot-eval``, report).

``cli_runs`` holds what every runner shares (the tiny preset's one ``lerobot-train`` argv, logged subprocesses);
``statistics`` the intervals every table reports (Student t over episodes and seeds, Wilson for success rates);
``so101_runs`` is the SO-101 quickstart and experiment. The scripts under ``examples/`` call
these. Nothing in the policy, the labelling or the simulator adapters (``sim/``) imports this package.
"""
