"""Types, SO(3), the noise model, the likelihood and its Fisher information, the CRLB (numpy only)."""
