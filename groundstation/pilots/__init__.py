"""Pilots: whatever decides the EE target. See ``base.Pilot``."""

from flyinghand.groundstation.pilots.base import Command, Observation, Pilot
from flyinghand.groundstation.pilots.scripted import scripted_pilot

__all__ = ["Command", "Observation", "Pilot", "scripted_pilot"]
