"""The shift suite's frozen scene files, written once by causal_act/sim/suite.py (docs/suite.md)."""
