"""The quadrotor: the Appendix model (numpy single-state and batched torch) and its Jacobians."""
