"""The agent (torch): the CNN and its recurrent heads (:mod:`~common.agent.models`, the LTC cell in
:mod:`~common.agent.ltc`), exploration, acting in vectorised environments, batched inference for remote
actors, the gate on incoming weights, greedy evaluation and saliency.

This file imports nothing, so that :mod:`common.agent.weights_gate` stays importable without torch.
"""
