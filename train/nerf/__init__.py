"""Instant-NGP NeRF: hash grid encoding, density/albedo field, occupancy-grid ray marching.

``load_field(run_dir_or_file)`` reads Stage I's ``field.pt`` back into an ``NGPField``.
"""
from .io import FieldFileError, load_field, load_occupancy, read_field_file, save_field

__all__ = ["FieldFileError", "load_field", "load_occupancy", "read_field_file", "save_field"]
