"""Stage II's avatar: the hybrid Gaussians (free + mesh-bound), their posing, LBS weights and NRDeform.

The posing modules (``posing``) are the ones ``dwg.export`` freezes to ONNX, so the trained and the
exported avatar run the same code.
"""
