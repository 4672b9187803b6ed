"""Inference of the flux from observations: ES-MDA, exact posteriors and scores of a belief.

Holds :mod:`~fluxpilot.inference.esmda` (the batched iterative ensemble Kalman filter over
(flights, members), sequential and whole-flight), :mod:`~fluxpilot.inference.exact` (the exact
posterior by quadrature, ES-MDA's referee) and :mod:`~fluxpilot.inference.scores` (CRPS, KL,
entropy).

May import: :mod:`fluxpilot.kernels`, :mod:`fluxpilot.errors`. The forward model stays
outside: methods receive footprints (ppm per unit flux) as arrays.
"""
