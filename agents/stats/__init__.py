"""Statistics that treat each participant as a cluster of answers.

- ``clustered``: the primary tests between groups and of learning (GEE with an
  exchangeable working correlation, robust standard errors) and a random-intercept
  logistic model fitted by maximum likelihood (Gauss-Hermite quadrature);
- ``exclusion``: the study's exclusion rules, applied in one place;
- ``power``: simulated power of the clustered test from a pilot.
"""
