"""The MAVLink link both processes share: the HIL wire contract and its codec (``hil``),
MAVLink 2 framing (``framing``), the byte-stream parser (``stream``), signing
(``signing``), the one-peer guard (``hil_link``), the UDP / serial endpoints
(``endpoints``, ``serial_link``) and rate limiting (``ratelimit``).

Both the simulator and the autopilot import it; it imports nothing of ``autopilot``, and of
the rest of ``sitl`` only the aircraft's nominal constants (state and control indices,
surface limits) and the parameter blocks (tests/test_layering.py).
"""
