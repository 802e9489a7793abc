"""colmap-autocal: globally optimal stratified self-calibration for COLMAP models."""

from colmap_autocal.errors import AutocalError

__all__ = ["AutocalError"]
__version__ = "0.1.0"
