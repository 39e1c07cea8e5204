"""The central inference service of the remote-inference mode (the paper's AI node)."""
