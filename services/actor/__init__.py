"""The actor process: ViZDoom environments, batched inference, experience and episodes out."""
