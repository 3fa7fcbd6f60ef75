"""Online RL for the base policy and the stride adaptor: DPPO, D3P's adaptor PPO, the three stages."""
