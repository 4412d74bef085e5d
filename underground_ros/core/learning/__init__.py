"""The learned parts: the SDF VAE, the control flow of FlowMPPI, the OOD prior, training and storage."""
