"""Experiment runners: the simulator experiments driven through LeRobot's own CLIs (record, label, ``lerobot-train``,
``lerobot-eval``, report).

``cli_runs`` holds what every runner shares (the tiny preset's one ``lerobot-train`` argv, logged subprocesses);
``statistics`` the intervals every table reports (Student t over episodes and seeds, Wilson for success rates);
``so101_runs`` is the SO-101 quickstart and experiment; the SO-101 sweep (the history-dependent task) is
``so101_sweep_analysis`` (what one frame can know, exactly: the single-frame bounds; how closed-loop chunks are
read), ``so101_sweep_heldout`` (a checkpoint's held-out measures), ``so101_sweep_tables`` (the rows and the tables
with their paired differences) and ``so101_sweep_runner`` (record, train, measure, evaluate, resume). The scripts under
``examples/`` are thin CLIs over these. Nothing in the policy, the labelling or the simulator adapters (``sim/``)
imports this package.
"""
