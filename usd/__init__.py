"""dwg.usd: the avatar asset format (one .usdz holding Gaussians, skeleton, part meshes and ONNX graphs).

Never imports torch, and nothing else of dwg: it is the bottom of the import chain.
"""

from dwg.usd.asset import (  # noqa: E402
    FORMAT_VERSION, FREE_INFLUENCES, GRAPH_NAMES, AssetError, AvatarAsset, PartMesh, read_avatar,
    validate, validate_package, write_avatar,
)

__all__ = ["FORMAT_VERSION", "FREE_INFLUENCES", "GRAPH_NAMES", "AssetError", "AvatarAsset", "PartMesh",
           "read_avatar", "validate", "validate_package", "write_avatar"]
