"""Environments tdterm defines itself, registered with Gymnasium as ``tdterm/NAME-v0`` when
this package is imported (tdterm.tasks imports it for a task whose env id starts ``tdterm/``)."""

import gymnasium as gym

__all__ = ["SWING_CHAIN_ID"]

SWING_CHAIN_ID = "tdterm/SwingChain-v0"

if SWING_CHAIN_ID not in gym.registry:
    gym.register(SWING_CHAIN_ID, entry_point="tdterm.envs.swing_chain:SwingChainEnv")
