"""causal-act: Causal-ACT on the simulated ALOHA cube-transfer task."""

__version__ = "0.1.0"
