"""Load tests for the D3P policy server: closed-loop robots and open-loop Poisson arrivals."""
