"""RELION's ``postprocess.star`` (``data_general``, ``data_fsc``, ``data_guinier``), which
RELION's CTF refinement and Bayesian polishing take (``--f``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from cryoalign.types import FSCCurve
from cryoalign.validate.sharpening import Sharpened

from .star import PathLike, write_star


def write_postprocess_star(path: PathLike, summary: dict, curves: dict[str, FSCCurve],
                           sharpened: Sharpened) -> None:
    """Write a post-processing run's figures with RELION's labels: ``summary`` (the
    ``postprocess.json`` dict), ``curves`` (``corrected``, ``unmasked``, ``masked``,
    ``phase randomised masked``) and the Guinier plots of ``sharpened``."""
    general = {"rlnFinalResolution": summary["resolution_angstrom"],
               "rlnBfactorUsedForSharpening": summary["bfactor"],
               "rlnUnfilteredMapHalf1": summary["inputs"]["half1"]["path"],
               "rlnUnfilteredMapHalf2": summary["inputs"]["half2"]["path"],
               "rlnMaskName": summary["inputs"]["mask"]["path"],
               "rlnRandomiseFrom": summary["randomised_from_angstrom"] or 0.0}
    fit = summary.get("guinier_fit")
    if fit:
        general.update(rlnFittedSlopeGuinierPlot=fit["slope"], rlnFittedInterceptGuinierPlot=fit["intercept"],
                       rlnCorrelationFitGuinierPlot=fit["r_squared"])
    f = curves["corrected"].frequency_per_angstrom
    fsc = pd.DataFrame({
        "rlnSpectralIndex": np.arange(len(f)), "rlnResolution": f,
        "rlnAngstromResolution": np.where(f > 0, 1.0 / np.where(f > 0, f, 1.0), 999.0),
        "rlnFourierShellCorrelationCorrected": curves["corrected"].values,
        "rlnFourierShellCorrelationUnmaskedMaps": curves["unmasked"].values,
        "rlnFourierShellCorrelationMaskedMaps": curves["masked"].values,
        "rlnCorrectedFourierShellCorrelationPhaseRandomizedMaskedMaps":
            curves["phase randomised masked"].values})
    finite = np.isfinite(sharpened.guinier_original)
    guinier = pd.DataFrame({
        "rlnResolutionSquared": sharpened.s2_per_angstrom2[finite],
        "rlnLogAmplitudesOriginal": sharpened.guinier_original[finite],
        "rlnLogAmplitudesWeighted": np.nan_to_num(sharpened.guinier_weighted[finite], nan=-99.0),
        "rlnLogAmplitudesSharpened": np.nan_to_num(sharpened.guinier_sharpened[finite], nan=-99.0)})
    write_star(path, {"general": pd.DataFrame({k: [v] for k, v in general.items()}), "fsc": fsc,
                      "guinier": guinier})
