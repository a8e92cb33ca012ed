"""The built-in control laws, each a client of the controller interface (:mod:`autopilot.law`):

* :mod:`autopilot.laws.eso` — the paper's: FTCD + nonlinear ESO + backstepping (Figure 2);
* :mod:`autopilot.laws.acfb` — adaptive command-filtered backstepping (comparator);
* :mod:`autopilot.laws.pid` — cascaded PID (comparator).
"""
