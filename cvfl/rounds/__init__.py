"""The neutral layer of a round: what the MEC server and the vehicles both speak.

Message types (:mod:`cvfl.rounds.messages`), the emulated timeline
(:mod:`cvfl.rounds.timeline`), the settlement of a round
(:mod:`cvfl.rounds.settlement`) and the algorithm seam
(:mod:`cvfl.rounds.algorithm`). It imports only :mod:`cvfl.common`; both
``cvfl.server`` and ``cvfl.vehicle`` import it, never each other.
"""
