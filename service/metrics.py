"""Prometheus metrics, one registry per app (so several apps in one process, as in tests, do not clash)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter("cctnet_http_requests", "HTTP requests", ["route", "method", "status"],
                                registry=self.registry)
        self.latency = Histogram("cctnet_http_request_seconds", "request latency", ["route", "method"],
                                 buckets=LATENCY_BUCKETS_S, registry=self.registry)
        self.batch_size = Histogram("cctnet_inference_batch_size", "scans per forward pass",
                                    buckets=BATCH_BUCKETS, registry=self.registry)
        self.queue_depth = Gauge("cctnet_inference_queue_depth", "scans waiting for the encoder",
                                 registry=self.registry)
        self.keyframes = Gauge("cctnet_map_keyframes", "keyframes per map", ["map"], registry=self.registry)
