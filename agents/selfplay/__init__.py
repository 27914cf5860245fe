"""Self-play in the particle worlds: the paper's robustness and uniform tables, and figures.

A *team* is one MADDPG training run of one method (prototype, one-hot or continuous
communication) in one world setting with one seed (seed = trial index, as in the paper),
scored as its mean episode return over 500 evaluation episodes without channel noise and
with greedy (argmax / noiseless) policies. A table cell is the median and the standard
error (sample std / sqrt(n)) of its teams' scores.

- :mod:`agents.selfplay.rows`: the table rows (world settings, methods, the paper's numbers).
- :mod:`agents.selfplay.training`: building, training, scoring, saving and loading a team.
- :mod:`agents.selfplay.sweep`: a resumable sweep of teams through :mod:`agents.runner`.
- :mod:`agents.selfplay.tables`: cells (median, standard error) and the printed tables.
- :mod:`agents.selfplay.figures`: the prototype, path and interpolation figures.
"""
