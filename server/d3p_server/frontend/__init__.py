"""The frontend: the transports (gRPC d3p.v1, HTTP, KServe v2 over both, the openpi websocket),
the one request envelope (``service``), per-stream mode state (``streams``) and the frontend's
metrics. No torch. It imports the wire layer, never the engine."""
