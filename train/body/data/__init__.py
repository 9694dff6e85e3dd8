"""The free body (Anny/MakeHuman CC0 in the SMPL-X npz format) and its part files."""
