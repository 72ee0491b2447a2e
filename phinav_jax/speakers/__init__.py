"""Hindsight speakers (paper Sec. 3.3): write an instruction I_H for the path the agent executed."""
