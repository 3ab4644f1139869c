"""Auxiliary observation-reconstruction loss: the encoder keeps every direction of what it sees.

The diffusion loss asks the observation encoder only for what an action needs. A cue that matters a hundred
frames later gets little say in how its frame is embedded (of the samples that encode the cue frame with gradient,
only the few at the decision depend on the cue, and their gradient reaches it through many compressor passes), so
training can squeeze the cues onto a line, one between the two others: the memory still tells them apart by
distance, but the denoiser reads the middle cue as a blend of its neighbours and sends it to either one
(docs/memory_sweep.md: alone, this loss kept the cues apart without lifting success at 3000 steps). One linear layer that must give back each frame's low-dimensional
inputs from its embedding cannot decode a point between two others as anything but a blend of theirs, so
minimising it keeps distinct inputs affinely apart in the embedding, at the cost of a matrix product per frame.
"""

from __future__ import annotations

from torch import Tensor, nn


class ObservationReconstructionHead(nn.Module):
    def __init__(self, dim: int, low_dim: int):
        super().__init__()
        self.linear = nn.Linear(dim, low_dim)

    def errors(self, embeddings: Tensor, inputs: Tensor) -> Tensor:
        """embeddings (..., D) of frames whose normalised low-dim inputs are (..., d). Returns the mean squared
        error per frame (...)."""
        return (self.linear(embeddings) - inputs).pow(2).mean(-1)
