"""Environments tdterm defines itself, registered with Gymnasium as ``tdterm/NAME-vN`` when
this package is imported (tdterm.train.tasks imports it for a task whose env id starts ``tdterm/``)."""

import gymnasium as gym

__all__ = ["SWING_CHAIN_ID", "SWING_CHAIN_V1_ID"]

SWING_CHAIN_ID = "tdterm/SwingChain-v0"  # the first version: kept, so that its runs rebuild it
SWING_CHAIN_V1_ID = "tdterm/SwingChain-v1"  # no pivot contact, lighter links, two motors a VSA, noisy sensors

if SWING_CHAIN_ID not in gym.registry:
    gym.register(SWING_CHAIN_ID, entry_point="tdterm.train.envs.swing_chain:SwingChainEnv")
if SWING_CHAIN_V1_ID not in gym.registry:
    gym.register(SWING_CHAIN_V1_ID, entry_point="tdterm.train.envs.swing_chain_v1:SwingChainV1Env")
