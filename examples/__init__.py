"""Control laws written against the controller interface (:mod:`autopilot.law`), as a user
of saucer-sitl would write their own: fly one with ``saucer-sitl fly --controller
examples.lqr:Law`` from the repository root (docs/own-controller.md).

* :mod:`examples.lqr` — LQR with integral action on the linearised Eq. (2) model, designed
  with SciPy's Riccati solver;
* :mod:`examples.adrc` — cascaded linear-ESO ADRC with Gao's bandwidth parameterisation.
"""
