"""Layout of the controller output vector shared by all controllers (telemetry reads it;
nothing feeds it back). Unused entries of a controller are 0. H_EST, MU_EST, THETA_EST and
Q_EST are the estimate the law flew on (:func:`autopilot.control_step.law_result`),
compared with the simulator's truth in ``estimation_error`` (:mod:`telemetry.metrics`)."""

(DELTA1, DELTA2, DELTA3, THROTTLE, H_D, H_D_DOT, MU_R, THETA_R, Q_R, X_MU_R, X_THETA_R, X_Q_R,
 Z_H, Z_MU, Z_THETA, Z_Q, D_MU_HAT, D_Q_HAT, H_EST, MU_EST, FAULT, THETA_EST, Q_EST) = range(23)
N_OUT = 23

#: (name, unit) of each output in the order above: the history columns and the units a run
#: directory's Parquet schema carries (UDUNITS strings; "1": dimensionless, a fraction or a code).
COLUMNS = (("delta1_rad", "rad"), ("delta2_rad", "rad"), ("delta3_rad", "rad"), ("throttle", "1"),
           ("h_d_m", "m"), ("h_d_dot_m_s", "m/s"), ("mu_r_rad", "rad"), ("theta_r_rad", "rad"),
           ("q_r_rad_s", "rad/s"), ("x_mu_r_rad_s", "rad/s"), ("x_theta_r_rad_s", "rad/s"),
           ("x_q_r_rad_s2", "rad/s^2"), ("z_h_m", "m"), ("z_mu_rad", "rad"), ("z_theta_rad", "rad"),
           ("z_q_rad_s", "rad/s"), ("d_mu_hat_rad_s", "rad/s"), ("d_q_hat_rad_s2", "rad/s^2"),
           ("h_est_m", "m"), ("mu_est_rad", "rad"), ("fault", "1"), ("theta_est_rad", "rad"),
           ("q_est_rad_s", "rad/s"))
NAMES = tuple(n for n, _ in COLUMNS)
UNITS = dict(COLUMNS)
assert len(NAMES) == N_OUT
