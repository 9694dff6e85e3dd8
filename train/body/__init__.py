"""Body layer: our own SMPL-X forward pass in torch, and the model loader."""
