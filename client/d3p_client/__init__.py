"""Client SDK for the D3P policy server. Installs without torch; the serving issue fills it in."""

__version__ = "0.1.0"
