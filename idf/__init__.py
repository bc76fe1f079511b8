"""idf: learned implicit distance functions (IDF) for robot manipulators.

The core package: robot loading, exact distances (ground truth), datasets and the model.
It never imports a transport (zenoh) or a viewer (rerun); services wrap it.
"""

from idf.errors import IdfError, ValidationError

__all__ = ["IdfError", "ValidationError"]
__version__ = "0.1.0"
