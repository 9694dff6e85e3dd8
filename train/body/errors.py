"""The one error the body layer raises for unusable model files, shared by the loader and the model."""
from dwg.usd.errors import DwgError


class BodyModelError(DwgError):
    """The body model files are missing or malformed (CLIs exit with status 2)."""
