"""Fixtures of the system tests."""

from tests.system.netns import namespaces

__all__ = ["namespaces"]
