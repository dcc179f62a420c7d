"""Top-down rendering of scenarios and rollouts, animations, and the paper's figures and tables.

Nothing here is on a jit path; matplotlib is imported lazily inside the functions that draw.
"""
