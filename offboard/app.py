"""The offboard application's public API: fly a mission over MAVLink (:func:`fly`), one flight's state machine
(:class:`Flight`), how it ends (:class:`HandBack`) and what it knows of a simulated world (:class:`GroundTruth`).
The implementation lives in :mod:`offboard.fly.app`; this module loads nothing of the SITL bridge."""

from offboard.fly.app import Flight, FlightError, FlightResult, GroundTruth, HandBack, fly

__all__ = ["Flight", "FlightError", "FlightResult", "GroundTruth", "HandBack", "fly"]
