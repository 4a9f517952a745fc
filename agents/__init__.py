"""Controllers behind one :class:`Agent` protocol, and the evaluation loop."""

from agents.base import Agent

__all__ = ["Agent"]
