"""The layout of the live-telemetry recording (:mod:`telemetry.rerun_stream` streams into it,
:mod:`telemetry.rerun_read` reads it back): its timelines, entities and blueprint.

Timelines: ``sim_time`` and ``wall_time`` (:mod:`telemetry.rerun_stream` says how each is stamped).

Entities (each a ``Scalars`` series; path ← history column; unit):

    ground truth (simulator, columns telemetry.history.SIM_COLUMNS)
      /altitude/h                    ← h_m              altitude h [m]
      /flight_path_angle/mu          ← mu_rad           flight path angle μ [rad]
      /angle_of_attack/alpha         ← alpha_rad        angle of attack α = θ − μ [rad]
      /pitch_angle/theta             ← theta_rad        pitch angle θ [rad]
      /pitch_rate/q                  ← q_rad_s          pitch rate q [rad/s]
      /elevator/delta1               ← delta1_rad       δ1LR flown (servo / saturated) [rad]
      /effectors/delta2              ← delta2_rad       δ2LR flown [rad]
      /effectors/delta3              ← delta3_rad       δ3 flown [rad]
      /disturbance_mu/d_mu           ← d_mu_rad_s       true compound disturbance d_μ [rad/s]
      /disturbance_mu/d_mu_ext       ← d_mu_ext_rad_s   its external part [rad/s]
      /disturbance_q/d_q             ← d_q_rad_s2       true compound disturbance d_q [rad/s²]
      /disturbance_q/d_q_ext         ← d_q_ext_rad_s2   its external part [rad/s²]
      /wind/u_g                      ← u_g_m_s          along-track wind + gust (+ forward) [m/s]
      /wind/w_g                      ← w_g_m_s          vertical wind + gust (+ down) [m/s]
      /wind_rate/q_g                 ← q_g_rad_s        pitch-rate gust q_g [rad/s]
    what the autopilot knows (columns autopilot.signals.NAMES)
      /altitude/h_d                  ← h_d_m            reference altitude h_d [m]
      /altitude/h_est                ← h_est_m          estimated altitude [m]
      /altitude_error/z_h            ← z_h_m            tracking error z_h = ĥ − h_d [m]
      /altitude_rate/h_d_dot         ← h_d_dot_m_s      ḣ_d [m/s]
      /flight_path_angle/mu_r        ← mu_r_rad         virtual control μ_r, Eq. (16) [rad]
      /flight_path_angle/mu_est      ← mu_est_rad       estimated μ [rad]
      /pitch_angle/theta_r           ← theta_r_rad      virtual control θ_r [rad]
      /pitch_rate/q_r                ← q_r_rad_s        virtual control q_r [rad/s]
      /differentiator/x_mu_r         ← x_mu_r_rad_s     FTCD derivative of μ_r [rad/s]
      /differentiator/x_theta_r      ← x_theta_r_rad_s  FTCD derivative of θ_r [rad/s]
      /differentiator/x_q_r          ← x_q_r_rad_s2     FTCD derivative of q_r [rad/s²]
      /tracking_error/z_mu           ← z_mu_rad         z_μ [rad]
      /tracking_error/z_theta        ← z_theta_rad      z_θ [rad]
      /tracking_error/z_q            ← z_q_rad_s        z_q [rad/s]
      /disturbance_mu/d_mu_hat       ← d_mu_hat_rad_s   ESO estimate of d_μ [rad/s]
      /disturbance_q/d_q_hat         ← d_q_hat_rad_s2   ESO estimate of d_q [rad/s²]
      /elevator/delta1_cmd           ← delta1_rad       commanded δ1LR [rad]

(The autopilot's delta2/delta3/throttle/fault slots are unused, always 0, and not logged; the
flown δ2, δ3 are under /effectors.) Truth and estimate of one quantity share a top-level
group, so rerun's own heuristics already put them in one plot.

Blueprint (sent as the default blueprint with every sink), tab "Paper Figures 3-9": Fig. 3a
/altitude, Fig. 3b /altitude_error, Fig. 4 /flight_path_angle, Fig. 5 /angle_of_attack,
Fig. 6 /pitch_rate, Fig. 7 /elevator, Fig. 8 /differentiator, Fig. 9a /disturbance_mu,
Fig. 9b /disturbance_q; tab "Loop internals": /pitch_angle, /tracking_error, /altitude_rate,
/effectors, /wind, /wind_rate. The time panel starts on ``sim_time``.
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb

from autopilot import signals as sig
from telemetry import history as hc

SIM_TIMELINE, WALL_TIMELINE = "sim_time", "wall_time"

SIDES = ("sim", "autopilot")


@dataclass(frozen=True)
class Entity:
    """One logged series: entity path, source side and history column, legend, unit."""

    path: str
    side: str
    column: str
    label: str
    unit: str


def _e(path, side, column, label, unit):
    return Entity(path, side, column, label, unit)


ENTITIES: tuple[Entity, ...] = (
    _e("/altitude/h", "sim", "h_m", "h (truth)", "m"),
    _e("/flight_path_angle/mu", "sim", "mu_rad", "μ (truth)", "rad"),
    _e("/angle_of_attack/alpha", "sim", "alpha_rad", "α (truth)", "rad"),
    _e("/pitch_angle/theta", "sim", "theta_rad", "θ (truth)", "rad"),
    _e("/pitch_rate/q", "sim", "q_rad_s", "q (truth)", "rad/s"),
    _e("/elevator/delta1", "sim", "delta1_rad", "δ1LR flown", "rad"),
    _e("/effectors/delta2", "sim", "delta2_rad", "δ2LR flown", "rad"),
    _e("/effectors/delta3", "sim", "delta3_rad", "δ3 flown", "rad"),
    _e("/disturbance_mu/d_mu", "sim", "d_mu_rad_s", "d_μ (truth)", "rad/s"),
    _e("/disturbance_mu/d_mu_ext", "sim", "d_mu_ext_rad_s", "d_μ external part", "rad/s"),
    _e("/disturbance_q/d_q", "sim", "d_q_rad_s2", "d_q (truth)", "rad/s²"),
    _e("/disturbance_q/d_q_ext", "sim", "d_q_ext_rad_s2", "d_q external part", "rad/s²"),
    _e("/wind/u_g", "sim", "u_g_m_s", "u_g along track", "m/s"),
    _e("/wind/w_g", "sim", "w_g_m_s", "w_g down", "m/s"),
    _e("/wind_rate/q_g", "sim", "q_g_rad_s", "q_g", "rad/s"),
    _e("/altitude/h_d", "autopilot", "h_d_m", "h_d", "m"),
    _e("/altitude/h_est", "autopilot", "h_est_m", "h estimate", "m"),
    _e("/altitude_error/z_h", "autopilot", "z_h_m", "z_h = ĥ − h_d", "m"),
    _e("/altitude_rate/h_d_dot", "autopilot", "h_d_dot_m_s", "ḣ_d", "m/s"),
    _e("/flight_path_angle/mu_r", "autopilot", "mu_r_rad", "μ_r", "rad"),
    _e("/flight_path_angle/mu_est", "autopilot", "mu_est_rad", "μ estimate", "rad"),
    _e("/pitch_angle/theta_r", "autopilot", "theta_r_rad", "θ_r", "rad"),
    _e("/pitch_rate/q_r", "autopilot", "q_r_rad_s", "q_r", "rad/s"),
    _e("/differentiator/x_mu_r", "autopilot", "x_mu_r_rad_s", "x_μr (FTCD dμ_r/dt)", "rad/s"),
    _e("/differentiator/x_theta_r", "autopilot", "x_theta_r_rad_s", "x_θr (FTCD dθ_r/dt)", "rad/s"),
    _e("/differentiator/x_q_r", "autopilot", "x_q_r_rad_s2", "x_qr (FTCD dq_r/dt)", "rad/s²"),
    _e("/tracking_error/z_mu", "autopilot", "z_mu_rad", "z_μ", "rad"),
    _e("/tracking_error/z_theta", "autopilot", "z_theta_rad", "z_θ", "rad"),
    _e("/tracking_error/z_q", "autopilot", "z_q_rad_s", "z_q", "rad/s"),
    _e("/disturbance_mu/d_mu_hat", "autopilot", "d_mu_hat_rad_s", "d_μ ESO estimate", "rad/s"),
    _e("/disturbance_q/d_q_hat", "autopilot", "d_q_hat_rad_s2", "d_q ESO estimate", "rad/s²"),
    _e("/elevator/delta1_cmd", "autopilot", "delta1_rad", "δ1LR commanded", "rad"),
)

_COLUMNS = {"sim": hc.SIM_COLUMNS, "autopilot": sig.NAMES}
#: (tab, view title, origin) of the default blueprint.
VIEWS = (
    ("Paper Figures 3-9", "Fig. 3a altitude h, h_d [m]", "/altitude"),
    ("Paper Figures 3-9", "Fig. 3b tracking error z_h [m]", "/altitude_error"),
    ("Paper Figures 3-9", "Fig. 4 flight path angle μ [rad]", "/flight_path_angle"),
    ("Paper Figures 3-9", "Fig. 5 angle of attack α [rad]", "/angle_of_attack"),
    ("Paper Figures 3-9", "Fig. 6 pitch rate q [rad/s]", "/pitch_rate"),
    ("Paper Figures 3-9", "Fig. 7 elevator δ1LR [rad]", "/elevator"),
    ("Paper Figures 3-9", "Fig. 8 FTCD outputs x_μr, x_θr, x_qr", "/differentiator"),
    ("Paper Figures 3-9", "Fig. 9a d_μ vs ESO estimate [rad/s]", "/disturbance_mu"),
    ("Paper Figures 3-9", "Fig. 9b d_q vs ESO estimate [rad/s²]", "/disturbance_q"),
    ("Loop internals", "pitch angle θ, θ_r [rad]", "/pitch_angle"),
    ("Loop internals", "tracking errors z_μ, z_θ, z_q", "/tracking_error"),
    ("Loop internals", "reference rate ḣ_d [m/s]", "/altitude_rate"),
    ("Loop internals", "effectors δ2LR, δ3 flown [rad]", "/effectors"),
    ("Loop internals", "wind u_g, w_g (sitl.turbulence) [m/s]", "/wind"),
    ("Loop internals", "pitch-rate gust q_g [rad/s]", "/wind_rate"),
)

#: Truth is drawn dark blue; the autopilot's series of a group take the next colours.
_TRUTH_COLOR = (31, 119, 180)
_AP_COLORS = ((214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189))


def _color(e: Entity) -> tuple[int, int, int]:
    """Truth dark blue; the other series of a group (estimates, references, parts) in turn."""
    if e.side == "sim" and not e.path.endswith("_ext"):
        return _TRUTH_COLOR
    group = e.path.rsplit("/", 1)[0]
    others = [x for x in ENTITIES if x.path.rsplit("/", 1)[0] == group
              and (x.side != "sim" or x.path.endswith("_ext"))]
    return _AP_COLORS[others.index(e) % len(_AP_COLORS)]


def entities(side: str) -> tuple[Entity, ...]:
    """The entities one side logs."""
    return tuple(e for e in ENTITIES if e.side == side)


def blueprint() -> rrb.Blueprint:
    """The default layout: views mirroring the paper's Figures 3-9, then loop internals."""
    tabs: dict[str, list] = {}
    for tab, name, origin in VIEWS:
        tabs.setdefault(tab, []).append(rrb.TimeSeriesView(origin=origin, name=name))
    return rrb.Blueprint(
        rrb.Tabs(*(rrb.Grid(*views, name=tab) for tab, views in tabs.items())),
        rrb.TimePanel(timeline=SIM_TIMELINE),
        collapse_panels=False,
    )


__all__ = ["ENTITIES", "VIEWS", "Entity", "blueprint", "entities"]
