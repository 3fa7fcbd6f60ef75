"""D3P policy server: continuous batching over denoising steps, gRPC + HTTP, Prometheus metrics."""
