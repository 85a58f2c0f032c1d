"""File I/O: MRC maps/stacks, STAR files, RELION particle tables."""

from .errors import InputError
from .mrc import MrcStack, open_stack, read_images, read_map, write_map, write_stack
from .relion import (
                     check_particle_files,
                     load_particle_images,
                     locate,
                     read_particles,
                     read_poses,
                     resolve_image_path,
                     split_image_name,
                     write_particles,
)
from .star import read_star, write_star

__all__ = ["InputError", "MrcStack", "open_stack", "read_images", "read_map", "write_map",
           "write_stack", "check_particle_files", "load_particle_images", "locate", "read_particles",
           "read_poses", "resolve_image_path", "split_image_name", "write_particles", "read_star",
           "write_star"]
