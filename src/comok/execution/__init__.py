"""Execution: the arm carries out a planned chain in MuJoCo, and whole episodes (observe, predict,
plan, execute, check) with their timings."""
