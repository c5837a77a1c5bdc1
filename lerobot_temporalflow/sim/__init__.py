"""Simulation: SO-101 pick-and-place (recorder, env with a visible goal, runners), LIBERO set-up / calibration /
scripted demos, and a toy env for CI. Each simulator package is imported only when its env is built."""
