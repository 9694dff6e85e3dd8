"""Instant-NGP NeRF: hash grid encoding, density/albedo field, occupancy-grid ray marching."""
