"""icil: a reproducible, member-batched reimplementation of Invariant Causal Imitation Learning."""

__version__ = "0.1.0"
