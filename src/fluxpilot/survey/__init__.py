"""Field use: survey teams' flight logs, the flux they imply, and where to fly next.

Holds :mod:`~fluxpilot.survey.logs` (the flight-log CSV, validated reading, waypoint
averaging), :mod:`~fluxpilot.survey.formats` (other programs' logs: GasFlux CSV, PX4 ULog,
one reader for all), :mod:`~fluxpilot.survey.geo` (lat/lon to grid metres, a turned grid),
:mod:`~fluxpilot.survey.simulate` (a policy's flight as raw readings),
:mod:`~fluxpilot.survey.infer` (the flux posterior of a log, with diagnostics),
:mod:`~fluxpilot.survey.plans` (flight plans and their formats, a user's path, the next
waypoint of an ongoing flight) and :mod:`~fluxpilot.survey.missions` (a plan as a
QGroundControl mission or a KML for Google Earth).

May import: :mod:`fluxpilot.agents`, :mod:`fluxpilot.env`, :mod:`fluxpilot.inference`,
:mod:`fluxpilot.model`, :mod:`fluxpilot.kernels`, :mod:`fluxpilot.config`,
:mod:`fluxpilot.files`, :mod:`fluxpilot.errors`. Not the command line, run folders or plots.
"""
