"""Headless (Agg) matplotlib figures: trajectories (:mod:`.trajectories`), risk, training.

Figures are built with :class:`matplotlib.figure.Figure` directly, never ``pyplot``, so no
GUI backend or global state is touched. Import is lazy: nothing here imports matplotlib
until a plot is made.
"""
