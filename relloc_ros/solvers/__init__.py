"""Generic solvers: the small dense SDP (interior point; Clarabel adapter) and LM on SO(3) x R^3."""
