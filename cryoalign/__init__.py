"""cryoalign: SO(3) pose estimation and 3D reconstruction for cryo-EM and cryo-ET.

Importing the package has no side effects; subpackages are imported on use.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
