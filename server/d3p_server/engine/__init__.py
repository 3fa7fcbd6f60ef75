"""The engine: scheduler, runners and torch, one denoising step at a time (``core``), driven by the
engine process (``process``) or a thread of the frontend's process (``inprocess``). It imports the
wire layer, never the frontend."""
