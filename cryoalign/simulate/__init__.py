"""Simulated particles and subtomograms with known poses (ground truth for evaluation)."""

from cryoalign.simulate.particles2d import SPAConfig, random_particle_set, simulate_images
from cryoalign.simulate.subtomograms import SubtomoConfig, random_subtomo_set, simulate_subtomograms

__all__ = ["SPAConfig", "random_particle_set", "simulate_images", "SubtomoConfig",
           "random_subtomo_set", "simulate_subtomograms"]
