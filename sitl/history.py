"""The simulator's time-history columns (one row per control step): the core writes them,
telemetry names and stores them (:mod:`telemetry.history`, :mod:`telemetry.rundir`).

Like :mod:`autopilot.signals` for the autopilot, the table lives beside the core that fills
it, so the core never imports telemetry.
"""

import mmap

import numpy as np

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


class RowStore:
    """A flight's rows (float64 [steps, columns]) in anonymous memory that is committed as the
    rows are written and can be given back once they are stored elsewhere.

    ``rows`` is an ordinary C-contiguous writable array (the compiled step writes into
    ``rows[k]``), mapped with ``mmap`` rather than allocated with ``np.zeros`` so that
    :meth:`release` can return the pages of rows a shell has streamed to disk
    (``madvise(MADV_DONTNEED)``: they read as zeros afterwards). A process that streams its
    history thus holds at most a chunk or so of rows, however long the flight.
    """

    def __init__(self, steps: int, columns: int) -> None:
        self.row_bytes = 8 * columns
        # private: MADV_DONTNEED frees private anonymous pages (a shared mapping keeps them)
        self._map = mmap.mmap(-1, max(steps * self.row_bytes, 1), flags=mmap.MAP_PRIVATE,
                              prot=mmap.PROT_READ | mmap.PROT_WRITE)
        self.rows = np.frombuffer(self._map, np.float64, steps * columns).reshape(steps, columns)
        self.released = 0        # rows below this index may have been given back (read as zeros)
        self._freed = 0          # bytes given back: whole pages from the start

    def release(self, upto: int) -> None:
        """Rows below ``upto`` are stored elsewhere: give back the whole pages they fill."""
        b = upto * self.row_bytes // mmap.PAGESIZE * mmap.PAGESIZE
        if b > self._freed and hasattr(self._map, "madvise"):
            self._map.madvise(mmap.MADV_DONTNEED, self._freed, b - self._freed)
            self._freed = b
        self.released = max(self.released, upto)


#: (name, unit) of each column of the sensors history (sensors mode: one row per HIL_SENSOR
#: sent, steps 0 to the last; :func:`sitl.sensors.sensor_row_into`): what the simulator sent,
#: after failures, in SI (barometer temperature in °C as HIL_SENSOR carries it). A sensor
#: slower than the step holds its last value in the rows it is not new in; ``fields_updated``
#: (HIL_SENSOR_UPDATED_FLAGS, exact in float64) says which are new. ``gps_new`` is 1 in the
#: rows a HIL_GPS went out with; the ``gps_*`` columns hold the last fix sent (NaN before the
#: first).
SENSOR_TABLE = (("t_s", "s"), ("xacc_m_s2", "m/s^2"), ("yacc_m_s2", "m/s^2"), ("zacc_m_s2", "m/s^2"),
                ("xgyro_rad_s", "rad/s"), ("ygyro_rad_s", "rad/s"), ("zgyro_rad_s", "rad/s"),
                ("xmag_gauss", "gauss"), ("ymag_gauss", "gauss"), ("zmag_gauss", "gauss"),
                ("abs_pressure_pa", "Pa"), ("diff_pressure_pa", "Pa"), ("pressure_alt_m", "m"),
                ("temperature_degc", "degC"), ("fields_updated", "1"), ("gps_new", "1"),
                ("gps_lat_deg", "degree"), ("gps_lon_deg", "degree"), ("gps_alt_m", "m"),
                ("gps_vn_m_s", "m/s"), ("gps_ve_m_s", "m/s"), ("gps_vd_m_s", "m/s"), ("gps_eph_m", "m"),
                ("gps_epv_m", "m"), ("gps_fix_type", "1"), ("gps_satellites", "1"))
SENSOR_COLUMNS = tuple(n for n, _ in SENSOR_TABLE)
SENSOR_UNITS = dict(SENSOR_TABLE)
N_SENSOR_COLUMNS = len(SENSOR_COLUMNS)
