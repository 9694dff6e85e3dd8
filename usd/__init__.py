"""dwg.usd: the avatar asset format (one .usdz holding Gaussians, skeleton, part meshes and ONNX graphs).

schema (records, constants, validate) <- read / write; files (safe output) and errors are shared
by every layer. Never imports torch, and nothing else of dwg: it is the bottom of the import chain.
"""

from dwg.usd.errors import AssetError, DwgError
from dwg.usd.files import atomic_output, atomic_output_dir, check_output
from dwg.usd.read import read_avatar, validate_package
from dwg.usd.schema import (
    FORMAT_VERSION, FREE_INFLUENCES, GRAPH_NAMES, OPTIONAL_GRAPH_NAMES, AvatarAsset, BoundGaussians, FreeGaussians, Gaussians, PartMesh,
    Skeleton, validate,
)
from dwg.usd.write import write_avatar

__all__ = ["FORMAT_VERSION", "FREE_INFLUENCES", "GRAPH_NAMES", "OPTIONAL_GRAPH_NAMES", "AssetError", "AvatarAsset", "BoundGaussians",
           "DwgError", "FreeGaussians", "Gaussians", "PartMesh", "Skeleton", "atomic_output", "atomic_output_dir",
           "check_output", "read_avatar", "validate", "validate_package", "write_avatar"]
