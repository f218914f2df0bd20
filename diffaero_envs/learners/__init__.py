"""The differentiable learners (BPTT, SHAC, SHA2C) and their networks."""
