"""dwg.usd: the avatar asset format (one .usdz holding Gaussians, skeleton, part meshes and ONNX graphs, all in its stage).

schema (records, constants, validate) <- read / write; files (safe output) and errors are shared
by every layer. Never imports torch, and nothing else of dwg: it is the bottom of the import chain.
"""

from dwg.usd.errors import AssetError, DwgError
from dwg.usd.files import atomic_output, atomic_output_dir, check_output
from dwg.usd.read import read_avatar, validate_package
from dwg.usd.schema import (
    BODY_PART, FORMAT_VERSION, FREE_INFLUENCES, AvatarAsset, BoundGaussians, FreeGaussians, Gaussians, GraphRecord,
    PartMesh, Skeleton, validate,
)
from dwg.usd.write import write_avatar

__all__ = ["BODY_PART", "FORMAT_VERSION", "FREE_INFLUENCES", "AssetError", "AvatarAsset", "BoundGaussians",
           "DwgError", "FreeGaussians", "Gaussians", "GraphRecord", "PartMesh", "Skeleton", "atomic_output", "atomic_output_dir",
           "check_output", "read_avatar", "validate", "validate_package", "write_avatar"]
