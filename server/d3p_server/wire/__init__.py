"""The wire layer: what the frontend and the engine share, and nothing else — the message types
(``messages``), the outcome table (``errors``), each policy's facts read from its manifest
(``facts``), the IPC framing (``ipc``), the engine client interface (``client``, ``remote``) and
the helpers both wings' observability needs (``logutil``, ``metrics``). It imports neither wing."""
