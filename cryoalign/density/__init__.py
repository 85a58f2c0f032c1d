"""Ground-truth densities: maps from atomic models, and the shipped phantom."""

from cryoalign.density.atomic import density_from_model
from cryoalign.density.phantom import load_phantom

__all__ = ["density_from_model", "load_phantom"]
