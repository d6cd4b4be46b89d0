"""Closed-loop control: observation history, action queue and RTI's warm-start state for a batch of envs."""

from rtidp.control.controller import RTIController
from rtidp.control.history import ObsWindow

__all__ = ["RTIController", "ObsWindow"]
