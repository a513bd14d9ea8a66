"""Robot models used by the test problems (paper Section IV-d: the Staubli TX90L arm)."""

from sidechannel.robots import tx90l

__all__ = ["tx90l"]
