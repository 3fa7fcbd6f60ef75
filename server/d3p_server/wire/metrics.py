"""What both wings' metrics share: a registry and a cache of labelled children. Each process owns
the families it observes (``frontend.metrics``, ``engine.metrics``)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, generate_latest


class Families:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        self._children: dict = {}

    def child(self, metric, *values: str):
        """``metric.labels(*values)``, looked up once: every label set here is bounded (policy
        names, modes, outcomes), and the hot path asks for the same few on every request."""
        key = (metric, values)
        c = self._children.get(key)
        if c is None:
            c = self._children[key] = metric.labels(*values)
        return c

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
