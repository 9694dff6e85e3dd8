"""dwg.train: the torch trainer (body model, skeleton conditioning, NeRF, Gaussians, guidance).

Reuses dwg.runtime's numpy cameras and skeleton tables so training and playback share one definition.
"""
