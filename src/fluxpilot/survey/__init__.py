"""Field use: survey teams' flight logs, the flux they imply, and where to fly next.

Holds :mod:`~fluxpilot.survey.logs` (the flight-log CSV, validated reading, waypoint
averaging), :mod:`~fluxpilot.survey.geo` (lat/lon to grid metres),
:mod:`~fluxpilot.survey.simulate` (a policy's flight as raw readings),
:mod:`~fluxpilot.survey.infer` (the flux posterior of a log, with diagnostics) and
:mod:`~fluxpilot.survey.plans` (flight plans and their formats, a user's path, the next
waypoint of an ongoing flight).

May import: :mod:`fluxpilot.agents`, :mod:`fluxpilot.env`, :mod:`fluxpilot.inference`,
:mod:`fluxpilot.model`, :mod:`fluxpilot.config`, :mod:`fluxpilot.files`,
:mod:`fluxpilot.errors`. Not the command line, run folders or plots.
"""
