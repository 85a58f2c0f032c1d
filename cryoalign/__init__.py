"""cryoalign: SO(3) pose estimation and 3D reconstruction for cryo-EM and cryo-ET.

The library's entry points, for notebooks and scripts (imported on first use)::

    import cryoalign
    result = cryoalign.refine("sim/particles.star", "start.mrc", max_iter=4)   # in memory
    result.map, result.half_fsc.resolution_angstrom(0.143), result.history[-1]
    cryoalign.evaluate_run(result, "sim/particles.star", "sim/truth.mrc").summary

- :func:`refine` / :func:`sta`: :mod:`cryoalign.runs.refine_run` (a
  :class:`~cryoalign.runs.refine_run.RefineResult`; ``out=DIR`` also writes a run folder);
- :func:`abinitio`: an initial map from the particles alone (:mod:`cryoalign.runs.abinitio_run`);
- :func:`classify2d`: reference-free 2D classes (:mod:`cryoalign.runs.classify2d_run`);
- :func:`classify3d`: K 3D classes refined together (:mod:`cryoalign.runs.classify3d_run`);
- :func:`evaluate_run`: :mod:`cryoalign.runs.evaluation`;
- :class:`RefineConfig`: the options (:mod:`cryoalign.refinement.config`).

Importing the package has no side effects; subpackages are imported on use.
"""

__version__ = "0.1.0"

__all__ = ["RefineConfig", "__version__", "abinitio", "classify2d", "classify3d", "evaluate_run", "refine",
           "sta"]

_API = {"refine": "cryoalign.runs.refine_run", "sta": "cryoalign.runs.refine_run",
        "abinitio": "cryoalign.runs.abinitio_run", "classify3d": "cryoalign.runs.classify3d_run",
        "classify2d": "cryoalign.runs.classify2d_run",
        "evaluate_run": "cryoalign.runs.evaluation", "RefineConfig": "cryoalign.refinement.config"}


def __getattr__(name: str):
    """The entry points of ``_API``, imported on first use (PEP 562)."""
    if name not in _API:
        raise AttributeError(f"module 'cryoalign' has no attribute {name!r}")
    import importlib
    return getattr(importlib.import_module(_API[name]), name)
