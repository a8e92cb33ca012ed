"""The simulator's time-history columns (one row per control step): the core writes them,
telemetry names and stores them (:mod:`telemetry.history`, :mod:`telemetry.rundir`).

Like :mod:`autopilot.signals` for the autopilot, the table lives beside the core that fills
it, so the core never imports telemetry.
"""

#: (name, unit) of each simulator column (UDUNITS strings): names here, units in the Parquet
#: schema of a run directory (telemetry.rundir). ``u_g_m_s``, ``w_g_m_s``, ``q_g_rad_s``: the air the
#: plant flies in (sitl.turbulence: along-track + forward, vertical + down, pitch-rate gust;
#: steady wind, turbulence and discrete gusts together; zeros in calm air).
SIM_TABLE = (("t_s", "s"), ("h_m", "m"), ("mu_rad", "rad"), ("theta_rad", "rad"), ("q_rad_s", "rad/s"),
             ("alpha_rad", "rad"), ("delta1_rad", "rad"), ("delta2_rad", "rad"), ("delta3_rad", "rad"),
             ("d_mu_rad_s", "rad/s"), ("d_q_rad_s2", "rad/s^2"), ("d_mu_ext_rad_s", "rad/s"),
             ("d_q_ext_rad_s2", "rad/s^2"), ("u_g_m_s", "m/s"), ("w_g_m_s", "m/s"), ("q_g_rad_s", "rad/s"))
SIM_COLUMNS = tuple(n for n, _ in SIM_TABLE)
SIM_UNITS = dict(SIM_TABLE)
N_SIM = len(SIM_COLUMNS)
(C_T, C_H, C_MU, C_THETA, C_Q, C_ALPHA, C_D1, C_D2, C_D3, C_DMU, C_DQ, C_DMU_EXT,
 C_DQ_EXT, C_U_G, C_W_G, C_Q_G) = range(N_SIM)
