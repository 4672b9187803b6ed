"""Inference of the flux from observations: ES-MDA, exact posteriors and scores of a belief.

Holds :mod:`~fluxpilot.inference.esmda` (the batched iterative ensemble Kalman filter over
(flights, members), sequential and whole-flight), :mod:`~fluxpilot.inference.exact` (the exact
posterior by quadrature, ES-MDA's referee), :mod:`~fluxpilot.inference.scores` (CRPS, KL,
entropy), :mod:`~fluxpilot.inference.location` (the exact posterior of one source at an
unknown cell and its flux, from per-candidate running sums), :mod:`~fluxpilot.inference.marginal`
(that posterior's flux marginal, a mixture over the cells: CDF, quantiles, CRPS),
:mod:`~fluxpilot.inference.pairs`
(the same for two sources over cell pairs) and :mod:`~fluxpilot.inference.esmda_vector`
(ES-MDA on a parameter vector: several sources' log fluxes, and positions).

May import: :mod:`fluxpilot.kernels`, :mod:`fluxpilot.errors`. The forward model stays
outside: methods receive footprints (ppm per unit flux) as arrays.
"""
